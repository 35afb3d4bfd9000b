"""Model speed-ups: the folded first norm, the fused kernel and torch.compile keep the network's
function (checked against the plain-torch layer of `tests.models.pointconv_reference`)."""

import shutil

import pytest
import torch

from deformernet.models.config import DeformerNetConfig, EncoderConfig
from deformernet.models.deformernet import DeformerNet
from deformernet.models.pointconv import (
    CompiledFunction,
    PointConvSetAbstraction,
    compile_unavailable_reason,
)
from deformernet.models.policy import load_policy
from deformernet.models.zoo import shipped_checkpoint
from deformernet.training.config import Compute, LoopOptions, Schedule, TrainConfig
from deformernet.training.synthetic import SyntheticPairDataset
from deformernet.training.train import run_training
from tests.models.pointconv_reference import reference_forward


def clouds(n: int) -> torch.Tensor:
    ds = SyntheticPairDataset(n, seed=3)
    return torch.stack([ds[i]["cloud"] for i in range(n)])


def plain(fn, *args):  # type: ignore[no-untyped-def]
    """`fn(*args)` with every PointConv layer run by the plain-torch reference."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(PointConvSetAbstraction, "forward", reference_forward)
        return fn(*args)


@pytest.mark.parametrize("in_features", [0, 3])
@pytest.mark.parametrize("group_all", [False, True])
def test_folded_norm_is_the_same_layer_in_float64(in_features, group_all):
    torch.manual_seed(0)
    layer = PointConvSetAbstraction(in_features, (12, 9), group_all=group_all).double()
    for p in layer.parameters():  # non-trivial norm affines
        p.data.add_(0.1 * torch.randn_like(p))
    b, n, s, k = 2, 40, 10, 8
    xyz = torch.rand(b, n, 3, dtype=torch.float64) * 0.1
    feats = xyz if in_features == 3 else None
    dens = torch.rand(b, n, dtype=torch.float64) + 0.5
    centers = torch.stack([torch.randperm(n)[:s] for _ in range(b)])
    neighbors = torch.randint(0, n, (b, s, k))
    args = (xyz, feats, dens) if group_all else (xyz, feats, dens, centers, neighbors)
    ref = reference_forward(layer, *args)[1]
    got = layer(*args)[1]  # gradients on: the folded path
    torch.testing.assert_close(got, ref, rtol=1e-11, atol=1e-11)
    with torch.no_grad():  # the separate norm pass, or the fused kernel of sampled layers
        torch.testing.assert_close(layer(*args)[1], ref, rtol=1e-11, atol=1e-11)


def test_folded_norm_gradients_match():
    torch.manual_seed(1)
    model = DeformerNet().double()
    x = clouds(2).double()
    geom = model.compute_geometry(x).to(dtype=torch.float64)
    grads = []

    def backward() -> None:
        model.zero_grad()
        model.encode(x, geom).square().sum().backward()
        grads.append([p.grad.clone() for p in model.encoder.parameters()])

    plain(backward)
    backward()
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-8, atol=1e-10)


def test_folded_norm_float32_matches_within_float32_noise():
    torch.manual_seed(2)
    model = DeformerNet().eval()
    x = clouds(3)
    geom = model.compute_geometry(x)
    ref = plain(model.encode, x, geom).detach()
    got = model.encode(x, geom).detach()  # grad on: the folded path
    with torch.no_grad():
        exact = plain(model.double().encode, x.double(), geom.to(dtype=torch.float64))
    model.float()
    scale = exact.abs().max()
    # The folded statistics are computed in float64: no further from float64 than before.
    assert (got.double() - exact).abs().max() / scale < 5e-6
    assert (got - ref).abs().max() / ref.abs().max() < 5e-6


@pytest.mark.parametrize("name", ["box", "cylinder", "hemisphere"])
def test_shipped_checkpoints_load_and_predict_the_same(name):
    path = shipped_checkpoint(name, 5)
    assert path is not None
    model = load_policy(path).model
    ds = SyntheticPairDataset(2, seed=5)
    cur, goal = ds[0]["cloud"][None], ds[1]["goal"][None]
    with torch.no_grad():  # inference: the fused kernel where numba is installed
        infer = model(cur, goal)
        ref = plain(model, cur, goal)
    got = model(cur, goal).detach()  # gradients on: the folded training path
    tol = 1e-4 * max(ref.abs().max().item(), 1e-3)
    assert (got - ref).abs().max() <= tol
    assert (infer - ref).abs().max() <= tol


def test_compile_falls_back_cleanly_without_a_compiler(monkeypatch):
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    reason = compile_unavailable_reason()
    assert reason is not None and "C++ compiler" in reason
    torch.manual_seed(0)
    model = DeformerNet().eval()
    x = clouds(1)
    with torch.no_grad():
        ref = model.encode(x)
        with pytest.warns(UserWarning, match="unavailable"):
            got_reason = model.enable_compile()
        assert got_reason == reason
        torch.testing.assert_close(model.encode(x), ref, rtol=0, atol=0)
    model.enable_compile(False)
    assert model.encoder.compiled is None


def test_compile_failure_at_first_call_runs_eagerly(monkeypatch):
    calls = []

    def eager(t):
        calls.append(1)
        return t * 2

    fn = CompiledFunction(eager)
    if not fn.active:
        pytest.skip(f"compile unavailable here: {fn.failure}")

    def broken(*args):
        raise RuntimeError("inductor: C++ compile error\nmore")

    monkeypatch.setattr(fn, "_fn", broken)
    with pytest.warns(UserWarning, match="compile failed"):
        out = fn(torch.ones(2))
    torch.testing.assert_close(out, torch.full((2,), 2.0))
    assert not fn.active and "C++ compile error" in fn.failure
    fn(torch.ones(2))
    assert len(calls) == 2


@pytest.mark.slow
def test_compiled_encoder_matches_eager():
    if compile_unavailable_reason() is not None:
        pytest.skip(compile_unavailable_reason())
    torch.manual_seed(0)
    model = DeformerNet().eval()
    x = clouds(1)
    with torch.no_grad():
        geom = model.compute_geometry(x)
        ref = model.encode(x, geom)
        assert model.enable_compile() is None
        got = model.encode(x, geom)
    assert model.encoder.compiled.active and model.encoder.compiled.compile_seconds > 0
    assert (got - ref).abs().max() / ref.abs().max() < 1e-5
    # Training through the compiled encoder gives the eager gradients.
    model.train()
    xb = clouds(2)
    gb = model.compute_geometry(xb)
    grads = []
    for on in (False, True):
        model.enable_compile(on)
        model.zero_grad()
        model.encode(xb, gb).square().mean().backward()
        grads.append([p.grad.clone() for p in model.encoder.parameters()])
    a, b = (torch.cat([g.flatten() for g in gs]) for gs in grads)
    # float32 rounding, amplified by the DensityNet's GroupNorm(1, 1) (see pointconv.py).
    assert (a - b).abs().max() / a.abs().max() < 1e-3


def test_train_compile_option_without_compiler_trains_eagerly(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    tiny = DeformerNetConfig(
        encoder=EncoderConfig(num_points=128, npoints=(32, 8), nsamples=(8, 8)),
        head=(16, 8),
    )
    cfg = TrainConfig(
        data="synthetic:12",
        out=tmp_path / "run",
        schedule=Schedule(epochs=1, batch_size=4),
        model=tiny,
        compute=Compute(progress=False),
        loop=LoopOptions(precompute_geometry=True, tune_malloc=True, compile=True),
    )
    with pytest.warns(UserWarning, match="unavailable"):
        run = run_training(cfg)
    assert "compile unavailable, training eagerly" in capsys.readouterr().out
    assert (run / "best" / "config.json").is_file()
