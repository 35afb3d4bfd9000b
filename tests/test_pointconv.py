"""PointConv encoder: shapes, exact original-maths equivalence, invariances, gradients, geometry."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from deformernet.geometry import farthest_point_sample
from deformernet.models.pointconv import (
    CloudGeometry,
    DensityNet,
    EncoderConfig,
    PointConvEncoder,
    PointConvSetAbstraction,
    compute_geometry,
    original_linear_weight,
    stack_geometry,
    unbatch_geometry,
    xavier_init_,
)
from deformernet.training.precompute import GeometryCache, collate_pairs
from deformernet.training.synthetic import SyntheticPairDataset

TINY = EncoderConfig(num_points=96, npoints=(32, 8), nsamples=(8, 6), mlps=((12,), (16,), (24,)))


def _cloud(n: int = 1024, seed: int = 0) -> torch.Tensor:
    return SyntheticPairDataset(1, seed=seed, num_points=n)[0]["cloud"]


@pytest.fixture(scope="module")
def encoder() -> PointConvEncoder:
    torch.manual_seed(0)
    enc = PointConvEncoder(EncoderConfig())
    xavier_init_(enc)
    return enc.eval()


def test_output_shape_and_finite(encoder: PointConvEncoder) -> None:
    x = torch.stack([_cloud(seed=0), _cloud(seed=1)])
    with torch.no_grad():
        out = encoder(x)
    assert out.shape == (2, 256)
    assert torch.isfinite(out).all()
    assert out.abs().sum() > 0


def test_permuting_input_points_gives_the_same_output(encoder: PointConvEncoder) -> None:
    x = _cloud(seed=3)
    perm = torch.randperm(x.shape[0], generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a = encoder(x[None])
        b = encoder(x[perm][None])
    # Bit-identical in practice (canonical order inside compute_geometry); 1e-6 leaves room
    # for BLAS kernels that depend on memory alignment.
    torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


def test_precomputed_geometry_equals_on_the_fly(encoder: PointConvEncoder) -> None:
    ds = SyntheticPairDataset(3, seed=5)
    cache = GeometryCache(ds, encoder.cfg)
    batch = collate_pairs([cache[i] for i in range(3)])
    with torch.no_grad():
        cached = encoder(batch["cloud"], batch["cloud_geometry"])
        fly = encoder(batch["cloud"])
    assert torch.equal(cached, fly)


def test_batch_items_are_independent(encoder: PointConvEncoder) -> None:
    x = torch.stack([_cloud(seed=s) for s in range(3)])
    with torch.no_grad():
        together = encoder(x)
        alone = encoder(x[1:2])
    torch.testing.assert_close(together[1:2], alone, atol=1e-5, rtol=1e-5)


def test_geometry_is_deterministic_and_matches_definitions() -> None:
    cfg = EncoderConfig()
    x = _cloud(seed=7)
    g1 = compute_geometry(x, cfg)
    g2 = compute_geometry(x.clone(), cfg)
    for a, b in zip(g1, g2, strict=True):
        for ta, tb in zip(a, b, strict=True):
            assert torch.equal(ta, tb)
    # FPS centres: the set open3d FPS picks from the point farthest from the centroid.
    pts = x.double().numpy()
    start = int(np.argmax(((pts - pts.mean(0)) ** 2).sum(1)))
    ref = np.sort(farthest_point_sample(pts, 512, start_index=start))
    assert np.array_equal(np.sort(g1.centers[0].numpy()), ref)
    # kNN: exactly the 32 nearest input points of every centre.
    d = torch.cdist(x[g1.centers[0]].double(), x.double())
    nearest = d.topk(32, largest=False).indices.sort(-1).values
    assert torch.equal(g1.neighbors[0].sort(-1).values, nearest)
    # KDE: the original's formula, mean over all points of the layer's input.
    h = cfg.bandwidths[0]
    dd = torch.cdist(x.double(), x.double())
    kde = (torch.exp(-(dd**2) / (2 * h * h)) / (2.5 * h)).mean(-1)
    torch.testing.assert_close(g1.densities[0].double(), kde, rtol=1e-5, atol=0)
    # Later layers index the previous layer's centres; the last density covers its centres.
    assert g1.centers[1].max() < 512 and g1.neighbors[1].max() < 512
    assert g1.densities[1].shape == (512,) and g1.densities[2].shape == (128,)


def test_stack_and_unbatch_roundtrip() -> None:
    geoms = [compute_geometry(_cloud(96, seed=s), TINY) for s in range(2)]
    batched = stack_geometry(geoms)
    back = unbatch_geometry(batched, 1)
    for a, b in zip(back, geoms[1], strict=True):
        for ta, tb in zip(a, b, strict=True):
            assert torch.equal(ta.long() if not ta.is_floating_point() else ta, tb)


def _reference_layer(
    layer: PointConvSetAbstraction,
    xyz: torch.Tensor,
    feats: torch.Tensor | None,
    density: torch.Tensor,
    centers: torch.Tensor | None,
    neighbors: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The original PointConvDensitySetAbstraction, channels-first, concat then conv (+ sigmoid)."""

    def gn(x: torch.Tensor, norm: torch.nn.GroupNorm) -> torch.Tensor:
        return F.group_norm(x, 1, norm.weight, norm.bias, norm.eps)

    def conv(x: torch.Tensor, lin: torch.nn.Linear) -> torch.Tensor:  # 1x1 conv on [B,C,K,S]
        return torch.einsum("bcks,oc->boks", x, lin.weight) + lin.bias.view(1, -1, 1, 1)

    b = xyz.shape[0]
    inv = 1.0 / density
    if layer.group_all:
        new_xyz = xyz.mean(1, keepdim=True)
        g_xyz = (xyz - new_xyz).unsqueeze(1)  # [B, 1, N, 3]
        g_pts = feats.unsqueeze(1) if feats is not None else None
        g_den = inv.view(b, 1, -1, 1)
    else:
        bi = torch.arange(b).view(b, 1, 1)
        new_xyz = xyz[torch.arange(b).view(b, 1), centers]
        g_xyz = xyz[bi, neighbors] - new_xyz.unsqueeze(2)
        g_pts = feats[bi, neighbors] if feats is not None else None
        g_den = inv[bi, neighbors].unsqueeze(-1)
    new_points = torch.cat([g_xyz, g_pts], -1) if g_pts is not None else g_xyz
    new_points = new_points.permute(0, 3, 2, 1)  # [B, C, K, S]
    for lin, norm in zip(layer.mlp, layer.mlp_norms, strict=True):
        new_points = F.relu(gn(conv(new_points, lin), norm))
    scale = g_den / g_den.max(dim=2, keepdim=True)[0]
    d = scale.permute(0, 3, 2, 1)
    dn = layer.densitynet
    for i, (lin, norm) in enumerate(zip(dn.linears, dn.norms, strict=True)):
        d = gn(conv(d, lin), norm)
        d = torch.sigmoid(d) if i == len(dn.linears) - 1 else F.relu(d)
    new_points = new_points * d
    w = g_xyz.permute(0, 3, 2, 1)
    for lin, norm in zip(layer.weightnet.linears, layer.weightnet.norms, strict=True):
        w = F.relu(gn(conv(w, lin), norm))
    s = new_points.shape[-1]
    out = torch.matmul(new_points.permute(0, 3, 1, 2), w.permute(0, 3, 2, 1)).reshape(b, s, -1)
    out = F.linear(out, original_linear_weight(layer), layer.linear.bias)
    out = F.relu(gn(out.permute(0, 2, 1), layer.norm_linear)).permute(0, 2, 1)
    return new_xyz, out


@pytest.mark.parametrize("in_features", [3, 10])
@pytest.mark.parametrize("group_all", [False, True])
def test_layer_matches_the_original_formulation(in_features: int, group_all: bool) -> None:
    torch.manual_seed(in_features + 10 * group_all)
    layer = PointConvSetAbstraction(in_features, (12, 9), group_all=group_all).double()
    xavier_init_(layer)
    for p in layer.parameters():  # non-trivial norm affine parameters too
        p.data.add_(0.1 * torch.randn_like(p))
    b, n = 2, 40
    xyz = torch.rand(b, n, 3, dtype=torch.float64) * 0.1
    feats = xyz.clone() if in_features == 3 else torch.randn(b, n, in_features, dtype=torch.float64)
    cfg = EncoderConfig(
        num_points=n, npoints=(16,), nsamples=(7,), mlps=((4,), (4,)), bandwidths=(0.1, 0.2)
    )
    geom = compute_geometry(xyz, cfg)
    dens = geom.densities[0]
    c, nb = (None, None) if group_all else (geom.centers[0], geom.neighbors[0])
    got_xyz, got = layer(xyz, feats, dens, c, nb)
    ref_xyz, ref = _reference_layer(layer, xyz, feats, dens, c, nb)
    torch.testing.assert_close(got_xyz, ref_xyz)
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("in_features", [3, 10])
def test_gradcheck_tiny_layer(in_features: int) -> None:
    torch.manual_seed(1)
    layer = PointConvSetAbstraction(in_features, (5,), group_all=False, weightnet_out=4).double()
    xavier_init_(layer)
    n = 12
    xyz = (torch.rand(1, n, 3, dtype=torch.float64) * 0.1).requires_grad_()
    feats = torch.randn(1, n, in_features, dtype=torch.float64, requires_grad=True)
    cfg = EncoderConfig(
        num_points=n, npoints=(4,), nsamples=(3,), mlps=((5,), (5,)), bandwidths=(0.1, 0.2)
    )
    geom = compute_geometry(xyz, cfg)

    def f(x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return layer(x, h, geom.densities[0], geom.centers[0], geom.neighbors[0])[1]

    assert torch.autograd.gradcheck(f, (xyz, feats), eps=1e-6, atol=1e-5)
    # and the parameters' gradients, through the whole layer
    params = [p for p in layer.parameters()]

    def g(*ps: torch.Tensor) -> torch.Tensor:
        out = torch.func.functional_call(
            layer,
            dict(zip((k for k, _ in layer.named_parameters()), ps, strict=True)),
            (xyz.detach(), feats.detach(), geom.densities[0], geom.centers[0], geom.neighbors[0]),
        )
        return out[1]

    assert torch.autograd.gradcheck(
        g, tuple(p.detach().requires_grad_() for p in params), eps=1e-6, atol=1e-5
    )


def test_densitynet_ends_in_a_sigmoid() -> None:
    torch.manual_seed(0)
    net = DensityNet()
    xavier_init_(net)
    out = net(torch.rand(2, 1, 350) * 10)  # channels-first [B, 1, S*K]
    assert out.min() > 0 and out.max() < 1


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="nsample"):
        EncoderConfig(
            num_points=64, npoints=(32,), nsamples=(100,), mlps=((4,), (4,)), bandwidths=(0.1, 0.2)
        )
    with pytest.raises(ValueError, match="mlps and bandwidths"):
        EncoderConfig(npoints=(512, 128), nsamples=(32, 64), mlps=((64,),))
    with pytest.raises(ValueError, match="points per cloud"):
        compute_geometry(torch.rand(100, 3), EncoderConfig())


def test_geometry_tuple_is_a_namedtuple() -> None:
    g = compute_geometry(_cloud(96), TINY)
    assert isinstance(g, CloudGeometry)
    assert len(g.centers) == 2 and len(g.neighbors) == 2 and len(g.densities) == 3
