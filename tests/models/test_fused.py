"""The fused inference kernel of the sampled PointConv layers (`models.fused`)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from deformernet.models import fused
from deformernet.models.config import DeformerNetConfig, EncoderConfig
from deformernet.models.deformernet import DeformerNet
from deformernet.models.pointconv import PointConvSetAbstraction, compute_geometry
from tests.models.pointconv_reference import reference_forward

pytestmark = pytest.mark.skipif(not fused.available(), reason="needs numba (the fast extra)")


def _reference(per_point, w_offset, offsets, neighbors, norm_w, norm_b, eps):  # type: ignore[no-untyped-def]
    """The tensor path's maths written out: gather, offset term, GroupNorm(1, C), ReLU."""
    b, s, k = neighbors.shape
    rows = torch.stack([per_point[i][neighbors[i].reshape(-1)] for i in range(b)])
    h = rows + offsets.reshape(b, s * k, 3) @ w_offset.t()  # [B, S*K, C]
    h = F.group_norm(h.transpose(1, 2), 1, norm_w, norm_b, eps).relu()
    return h.transpose(1, 2).reshape(b, s, k, -1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize(("n", "s", "k", "c"), [(64, 16, 8, 12), (40, 10, 40, 33)])
def test_kernel_equals_gather_norm_relu(dtype, n, s, k, c) -> None:
    g = torch.Generator().manual_seed(n + c)
    per_point = torch.randn(2, n, c, generator=g, dtype=dtype) + 0.3
    w_offset = torch.randn(c, 3, generator=g, dtype=dtype)
    offsets = 0.05 * torch.randn(2, s, k, 3, generator=g, dtype=dtype)
    neighbors = torch.randint(0, n, (2, s, k), generator=g)
    norm_w = torch.rand(c, generator=g, dtype=dtype) + 0.5
    norm_b = 0.1 * torch.randn(c, generator=g, dtype=dtype)
    got = fused.first_conv_norm_relu(per_point, w_offset, offsets, neighbors, norm_w, norm_b, 1e-5)
    ref = _reference(per_point, w_offset, offsets, neighbors, norm_w, norm_b, 1e-5)
    assert got.dtype == dtype and got.shape == (2, s, k, c)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    torch.testing.assert_close(got, ref, rtol=tol, atol=tol)
    # each sample is normalised with its own statistics
    one = fused.first_conv_norm_relu(
        per_point[1:], w_offset, offsets[1:], neighbors[1:], norm_w, norm_b, 1e-5
    )
    torch.testing.assert_close(one[0], got[1], rtol=tol, atol=tol)


def _encode(model: DeformerNet, x: torch.Tensor, reference: bool = False) -> torch.Tensor:
    """The encoder's inference output; `reference`: through the plain-torch layers."""
    with pytest.MonkeyPatch.context() as mp, torch.no_grad():
        if reference:
            mp.setattr(PointConvSetAbstraction, "forward", reference_forward)
        return model.encoder(x, compute_geometry(x, model.cfg.encoder))


def test_encoder_with_the_kernel_equals_the_plain_layers(monkeypatch) -> None:
    torch.manual_seed(0)
    model = DeformerNet().double().eval()
    x = (torch.rand(2, 1024, 3, dtype=torch.float64) * torch.tensor([0.2, 0.1, 0.05])).double()
    calls = []
    kernel = fused.first_conv_norm_relu
    monkeypatch.setattr(fused, "first_conv_norm_relu", lambda *a: calls.append(1) or kernel(*a))
    got = _encode(model, x)
    assert len(calls) == 2  # both sampled layers, not the group-all one
    ref = _encode(model, x, reference=True)
    assert len(calls) == 2
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    model32 = model.float()
    got32 = _encode(model32, x.float())
    assert len(calls) == 4
    assert (got32.double() - ref).abs().max() <= 1e-4 * ref.abs().max()
    # training (gradients on) never takes the kernel
    model32.train()
    model32.encoder(x[:1].float(), compute_geometry(x[:1].float(), model32.cfg.encoder))
    assert len(calls) == 4


def test_without_numba_the_tensor_path_runs(monkeypatch) -> None:
    torch.manual_seed(1)
    model = DeformerNet().double().eval()
    x = torch.rand(1, 1024, 3, dtype=torch.float64) * 0.1
    ref = _encode(model, x, reference=True)
    monkeypatch.setattr(fused, "available", lambda: False)
    monkeypatch.setattr(
        fused, "first_conv_norm_relu", lambda *a: pytest.fail("kernel used without numba")
    )
    torch.testing.assert_close(_encode(model, x), ref, rtol=1e-12, atol=1e-12)


def test_encoder_without_xyz_features_uses_the_kernel_too() -> None:
    torch.manual_seed(2)
    cfg = DeformerNetConfig(encoder=EncoderConfig(xyz_as_features=False))
    model = DeformerNet(cfg).double().eval()
    x = torch.rand(1, 1024, 3, dtype=torch.float64) * 0.1
    torch.testing.assert_close(
        _encode(model, x), _encode(model, x, reference=True), rtol=1e-12, atol=1e-12
    )
