"""DeformerNet, its checkpoints and the policy built on them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from deformernet.models.checkpoint import (
    MODEL_FILE,
)
from deformernet.models.config import DeformerNetConfig
from deformernet.models.deformernet import DeformerNet
from deformernet.models.policy import DeformerNetPolicy, load_policy
from deformernet.training.synthetic import SyntheticPairDataset

ORIGINAL_PARAMETERS = 1_466_836


@pytest.fixture(scope="module")
def model() -> DeformerNet:
    torch.manual_seed(0)
    return DeformerNet().eval()


@pytest.fixture(scope="module")
def pair() -> dict[str, torch.Tensor]:
    return SyntheticPairDataset(2, seed=11)[1]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory, model: DeformerNet) -> Path:
    return model.save_pretrained(
        tmp_path_factory.mktemp("ckpt") / "best",
        {"labels": {"units": "mm", "scale_from_metres": 1000.0}, "metrics": {"val_rmse_mm": 1.0}},
    )


def test_parameter_count_matches_the_original(model: DeformerNet) -> None:
    assert model.num_parameters == ORIGINAL_PARAMETERS


def test_default_architecture_is_the_released_one(model: DeformerNet) -> None:
    """DeformerNetConfig defaults: the released encoder (tests/test_pointconv.py checks its
    layers) and a 256 -> 128 -> 64 -> 32 -> 3 head on (goal - current), GroupNorm + ReLU."""
    cfg = DeformerNetConfig()
    assert cfg.head == (128, 64, 32) and cfg.out_dim == 3
    assert cfg.encoder.npoints == (512, 128) and cfg.encoder.nsamples == (32, 64)
    assert cfg.encoder.mlps == ((64,), (128,), (256,))
    dims = [(m.in_features, m.out_features) for m in (*model.head, model.out)]
    assert dims == [(256, 128), (128, 64), (64, 32), (32, 3)]
    assert [n.num_channels for n in model.head_norms] == [128, 64, 32]
    assert all(n.num_groups == 1 for n in model.head_norms)
    feat = torch.zeros(1, 256)
    with torch.no_grad():  # equal features: the head sees only their difference
        torch.testing.assert_close(
            model.forward_from_features(feat, feat),
            model.forward_from_features(feat + 1.0, feat + 1.0),
        )


def test_forward_shape_and_finite(model: DeformerNet) -> None:
    ds = SyntheticPairDataset(3, seed=1)
    cur = torch.stack([ds[i]["cloud"] for i in range(3)])
    goal = torch.stack([ds[i]["goal"] for i in range(3)])
    with torch.no_grad():
        out = model(cur, goal)
    assert out.shape == (3, 3)
    assert torch.isfinite(out).all()


def test_cached_goal_encoding_equals_full_forward(model: DeformerNet) -> None:
    ds = SyntheticPairDataset(3, seed=2)
    cur = torch.stack([ds[i]["cloud"] for i in range(3)])
    goal = ds[0]["goal"][None]
    with torch.no_grad():
        cur_feat = model.encode(cur)
        goal_feat = model.encode(goal)
        # A [1, C] goal encoding is broadcast over a batch of current clouds...
        steps = model.forward_from_features(cur_feat, goal_feat)
        assert torch.equal(steps, model.forward_from_features(cur_feat, goal_feat.expand(3, -1)))
        # ...and the split API is exactly what forward computes.
        assert torch.equal(
            model(cur[:1], goal), model.forward_from_features(model.encode(cur[:1]), goal_feat)
        )
    assert steps.shape == (3, 3)


def test_model_permutation_invariant(model: DeformerNet, pair: dict[str, torch.Tensor]) -> None:
    g = torch.Generator().manual_seed(3)
    p1, p2 = torch.randperm(1024, generator=g), torch.randperm(1024, generator=g)
    with torch.no_grad():
        a = model(pair["cloud"][None], pair["goal"][None])
        b = model(pair["cloud"][p1][None], pair["goal"][p2][None])
    torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


def test_model_module_does_not_import_mujoco() -> None:
    code = (
        "import sys, deformernet.models.deformernet, deformernet.models.policy, "
        "deformernet.training.train; print('mujoco' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_checkpoint_roundtrip_is_bit_identical(
    model: DeformerNet, ckpt: Path, pair: dict[str, torch.Tensor]
) -> None:
    loaded = DeformerNet.from_pretrained(ckpt)
    config = loaded.info
    assert config["parameters"] == ORIGINAL_PARAMETERS
    assert (ckpt / MODEL_FILE).stat().st_mode & 0o777 == 0o644  # readable by others
    assert config["architecture"]["encoder"]["npoints"] == [512, 128]
    with torch.no_grad():
        a = model(pair["cloud"][None], pair["goal"][None])
        b = loaded.eval()(pair["cloud"][None], pair["goal"][None])
    assert torch.equal(a, b)
    for (ka, va), (kb, vb) in zip(
        model.state_dict().items(), loaded.state_dict().items(), strict=True
    ):
        assert ka == kb and torch.equal(va, vb)


def test_checkpoint_rebuilds_a_non_default_architecture(tmp_path: Path) -> None:
    from deformernet.models.config import EncoderConfig

    cfg = DeformerNetConfig(
        encoder=EncoderConfig(num_points=256, npoints=(64, 16), nsamples=(8, 8)), head=(32, 16)
    )
    m = DeformerNet(cfg)
    loaded = DeformerNet.from_pretrained(m.save_pretrained(tmp_path / "c"))
    assert loaded.cfg == cfg
    assert loaded.num_parameters == m.num_parameters


def test_truncated_weights_fail_naming_the_file(ckpt: Path, tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "truncated"
    shutil.copytree(ckpt, bad)
    data = (bad / MODEL_FILE).read_bytes()
    (bad / MODEL_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=str(bad / MODEL_FILE)):
        DeformerNet.from_pretrained(bad)
    with pytest.raises(ValueError, match="truncated or foreign"):
        load_policy(bad)


def test_foreign_files_fail_clearly(ckpt: Path, tmp_path: Path) -> None:
    import shutil

    from safetensors.torch import save_file

    pickled = tmp_path / "pickled"
    shutil.copytree(ckpt, pickled)
    torch.save({"weights": torch.zeros(3)}, pickled / MODEL_FILE)  # a pickle, never read
    with pytest.raises(ValueError, match=str(pickled / MODEL_FILE)):
        DeformerNet.from_pretrained(pickled)

    other = tmp_path / "other_safetensors"
    shutil.copytree(ckpt, other)
    save_file({"conv.weight": torch.zeros(2, 2)}, str(other / MODEL_FILE))
    with pytest.raises(ValueError, match="not a deformernet-checkpoint file"):
        DeformerNet.from_pretrained(other)

    foreign_cfg = tmp_path / "foreign_cfg"
    shutil.copytree(ckpt, foreign_cfg)
    (foreign_cfg / "config.json").write_text('{"model_type": "bert"}')
    with pytest.raises(ValueError, match=str(foreign_cfg / "config.json")):
        DeformerNet.from_pretrained(foreign_cfg)

    with pytest.raises(FileNotFoundError, match="no such"):
        DeformerNet.from_pretrained(tmp_path / "missing")


def test_fp16_checkpoint_loads_into_fp32(
    model: DeformerNet, ckpt: Path, tmp_path: Path, pair: dict[str, torch.Tensor]
) -> None:
    half = DeformerNet.from_pretrained(ckpt).save_pretrained(tmp_path / "half", dtype=torch.float16)
    assert (half / MODEL_FILE).stat().st_size < 0.6 * (ckpt / MODEL_FILE).stat().st_size
    loaded = DeformerNet.from_pretrained(half)
    config = loaded.info
    assert config["dtype"] == "float16"
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    with torch.no_grad():
        a = model(pair["cloud"][None], pair["goal"][None])
        b = loaded.eval()(pair["cloud"][None], pair["goal"][None])
    torch.testing.assert_close(b, a, rtol=0.05, atol=0.05 * a.abs().max().item())
    policy = load_policy(half / "config.json")
    assert policy(pair["cloud"].numpy(), pair["goal"].numpy()).shape == (3,)


def test_policy_outputs_metres_and_caches_the_goal(
    model: DeformerNet, ckpt: Path, pair: dict[str, torch.Tensor]
) -> None:
    policy = load_policy(ckpt)
    cur, goal = pair["cloud"].numpy(), pair["goal"].numpy()
    dx = policy(cur, goal)
    assert dx.shape == (3,) and dx.dtype == np.float64
    with torch.no_grad():
        ref = model(pair["cloud"][None], pair["goal"][None])[0].double().numpy() / 1000.0
    np.testing.assert_allclose(dx, ref, rtol=1e-5, atol=1e-9)
    with pytest.raises(RuntimeError, match="set_goal"):
        policy.predict(cur)
    policy.set_goal(goal)
    np.testing.assert_allclose(policy.predict(cur), dx, rtol=1e-5, atol=1e-9)


def test_policy_resamples_any_size(model: DeformerNet) -> None:
    policy = DeformerNetPolicy(model)
    big = SyntheticPairDataset(1, seed=4, num_points=2000)[0]
    small = SyntheticPairDataset(1, seed=4, num_points=300)[0]
    a = policy(big["cloud"].numpy(), big["goal"].numpy())
    b = policy(small["cloud"].numpy(), small["goal"].numpy())
    assert np.isfinite(a).all() and np.isfinite(b).all()
    perm = np.random.default_rng(0).permutation(2000)
    c = policy(big["cloud"].numpy()[perm], big["goal"].numpy())
    np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-8)


def test_policy_rejects_bad_inputs(model: DeformerNet, pair: dict[str, torch.Tensor]) -> None:
    policy = DeformerNetPolicy(model)
    goal = pair["goal"].numpy()
    nan = pair["cloud"].numpy().copy()
    nan[5, 1] = np.nan
    with pytest.raises(ValueError, match="current: 1 of 1024 points are NaN"):
        policy(nan, goal)
    with pytest.raises(ValueError, match=r"goal: expected an \(N, 3\) array"):
        policy(pair["cloud"].numpy(), goal[:, :2])
    with pytest.raises(ValueError, match="current: has 10 points, at least 64"):
        policy(pair["cloud"].numpy()[:10], goal)
    with pytest.raises(ValueError, match="goal: has 63 points"):
        policy.set_goal(goal[:63])
    with pytest.raises(ValueError, match="current: cannot be read"):
        policy(["a", "b", "c"], goal)
