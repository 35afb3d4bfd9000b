"""The ONNX Runtime encoder (`models.onnx_runtime`) agrees with eager torch."""

import numpy as np
import pytest
import torch

from deformernet.models.deformernet import DeformerNet
from deformernet.models.policy import DeformerNetPolicy

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from deformernet.models.onnx_runtime import (  # noqa: E402
    OnnxDeformerNetPolicy,
    _ExportEncoder,
    geometry_inputs,
    onnx_policy,
)


def _cloud(seed: int, n: int = 1024) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * [0.04, 0.08, 0.01]
    pts[:, 2] += 0.02 * np.sin(20 * pts[:, 0])
    return pts.astype(np.float32)


@pytest.fixture(scope="module")
def model() -> DeformerNet:
    torch.manual_seed(0)
    return DeformerNet().eval()


def test_export_module_is_the_eager_encoder(model):
    x = torch.from_numpy(_cloud(0))[None]
    g = model.compute_geometry(x)
    with torch.no_grad():
        ref = model.encoder.encode_features(x, g)
        out = _ExportEncoder(model)(x, *geometry_inputs(g))
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)


def test_onnx_policy_matches_eager(model):
    eager = DeformerNetPolicy(model)
    onnx = OnnxDeformerNetPolicy(model, threads=1)
    goal = _cloud(1)
    for p in (eager, onnx):
        p.set_goal(goal)
    torch.testing.assert_close(onnx._goal_feat, eager._goal_feat, rtol=1e-4, atol=1e-4)
    for seed in (2, 3):
        cur = _cloud(seed, 1500)  # resampled to 1024 by both
        dx_e, dx_o = eager.predict(cur), onnx.predict(cur)
        np.testing.assert_allclose(dx_o, dx_e, rtol=1e-3, atol=1e-7)
        np.testing.assert_allclose(onnx(cur, goal), eager(cur, goal), rtol=1e-3, atol=1e-7)


def test_onnx_policy_wraps_a_loaded_policy_and_keeps_its_goal(model):
    eager = DeformerNetPolicy(model, label_scale=500.0)
    eager.set_goal(_cloud(4))
    wrapped = onnx_policy(eager)
    assert isinstance(wrapped, OnnxDeformerNetPolicy) and wrapped.label_scale == 500.0
    np.testing.assert_allclose(
        wrapped.predict(_cloud(5)), eager.predict(_cloud(5)), rtol=1e-3, atol=1e-7
    )


def test_onnx_policy_falls_back_to_eager_with_one_line(model, monkeypatch, capsys):
    from deformernet.models import onnx_runtime

    monkeypatch.setattr(onnx_runtime, "onnxruntime_unavailable_reason", lambda: "not installed")
    eager = DeformerNetPolicy(model)
    assert onnx_runtime.onnx_policy(eager) is eager
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and "not installed" in out
