"""PointConv encoder: shapes, an independent reference of the maths, invariances, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deformernet.geometry import farthest_point_sample
from deformernet.models.config import DeformerNetConfig, EncoderConfig
from deformernet.models.deformernet import DeformerNet
from deformernet.models.pointconv import (
    CloudGeometry,
    DensityNet,
    PointConvEncoder,
    PointConvSetAbstraction,
    compute_geometry,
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


# -- an independent reference (numpy, float64) ------------------------------------------------
#
# Written from the PointConv paper (Wu et al., CVPR 2019, eq. 4 and the density re-weighting of
# sec. 3.2) with the conventions of the released PointConv / DeformerNet code, which our layer
# documents: FPS centres starting at the point farthest from the centroid; kNN over the layer's
# input points, the centre itself included; relative coordinates (neighbour - centre), and the
# first layer also sees the absolute xyz as features, concatenated after them; Gaussian KDE
# mean_j exp(-|p_i - p_j|^2 / 2h^2) / 2.5h over ALL the layer's input points, inverted and
# divided by its maximum within each neighbourhood; every 1x1 conv followed by GroupNorm(1, C)
# over the whole cloud and a ReLU (the DensityNet's last one by a sigmoid); then
# sum_k W(offset_k) * density_k * h_k, flattened weight-major (w * C + c), a Linear, a
# GroupNorm(1, C) and a ReLU. The group-all layer centres on the mean of its input points.
# Nothing from deformernet.models.pointconv is called here: the module is only built, its
# weights read, and its outputs compared.

GN_EPS = 1e-5


def _np_params(module: torch.nn.Module) -> dict[str, np.ndarray]:
    return {k: v.detach().double().numpy() for k, v in module.state_dict().items()}


def _np_groupnorm(x: np.ndarray, gamma: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """GroupNorm(1, C) of one cloud's [..., C] array: statistics over every element."""
    mu, var = x.mean(), x.var()
    return (x - mu) / np.sqrt(var + GN_EPS) * gamma + beta


def _np_mlp(x: np.ndarray, p: dict[str, np.ndarray], lin: str, norm: str, n: int, last: str):
    for i in range(n):
        x = x @ p[f"{lin}.{i}.weight"].T + p[f"{lin}.{i}.bias"]
        x = _np_groupnorm(x, p[f"{norm}.{i}.weight"], p[f"{norm}.{i}.bias"])
        x = 1.0 / (1.0 + np.exp(-x)) if (i == n - 1 and last == "sigmoid") else np.maximum(x, 0)
    return x


def _np_fps(points: np.ndarray, n: int) -> np.ndarray:
    """Greedy farthest-point sampling from the point farthest from the centroid (ascending)."""
    chosen = [int(np.argmax(((points - points.mean(0)) ** 2).sum(1)))]
    dist = ((points - points[chosen[0]]) ** 2).sum(1)
    for _ in range(n - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, ((points - points[chosen[-1]]) ** 2).sum(1))
    return np.sort(np.array(chosen))


def _np_kde(points: np.ndarray, h: float) -> np.ndarray:
    sq = ((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    return np.exp(-sq / (2 * h * h)).mean(1) / (2.5 * h)


def _np_geometry(points: np.ndarray, npoint: int | None, nsample: int | None, h: float):
    """(centre indices or None, neighbour indices [S, K] or None, density [N]) of one layer."""
    density = _np_kde(points, h)
    if npoint is None:
        return None, None, density
    centres = _np_fps(points, npoint)
    sq = ((points[centres][:, None, :] - points[None, :, :]) ** 2).sum(-1)
    return centres, np.argsort(sq, axis=1, kind="stable")[:, :nsample], density


def _np_layer(p, n_mlp, points, feats, centres, nbrs, density):
    """One PointConv density set abstraction on one cloud -> (new points, new features)."""
    if centres is None:  # group-all
        new_points = points.mean(0, keepdims=True)
        nbrs = np.arange(len(points))[None]
    else:
        new_points = points[centres]
    offsets = points[nbrs] - new_points[:, None, :]  # [S, K, 3]
    x = offsets if feats is None else np.concatenate([offsets, feats[nbrs]], -1)
    h = _np_mlp(x, p, "mlp", "mlp_norms", n_mlp, "relu")  # [S, K, C]
    inv = (1.0 / density)[nbrs][..., None]  # [S, K, 1]
    scale = inv / inv.max(axis=1, keepdims=True)
    d = _np_mlp(scale, p, "densitynet.linears", "densitynet.norms", 3, "sigmoid")  # [S, K, 1]
    w = _np_mlp(offsets, p, "weightnet.linears", "weightnet.norms", 3, "relu")  # [S, K, 16]
    conv = np.einsum("skw,skc->swc", w * d, h).reshape(len(new_points), -1)  # w * C + c
    out = conv @ p["linear.weight"].T + p["linear.bias"]
    out = _np_groupnorm(out, p["norm_linear.weight"], p["norm_linear.bias"])
    return new_points, np.maximum(out, 0.0)


def _np_encoder(encoder: PointConvEncoder, cloud: np.ndarray) -> list[tuple[np.ndarray, ...]]:
    """Every layer's (points, features) for one cloud [N, 3], as the released encoder runs."""
    cfg = encoder.cfg
    points, feats = cloud, (cloud if cfg.xyz_as_features else None)
    outs = []
    for i, layer in enumerate(encoder.layers):
        sampled = i < len(cfg.npoints)
        c, nb, dens = _np_geometry(
            points,
            cfg.npoints[i] if sampled else None,
            cfg.nsamples[i] if sampled else None,
            cfg.bandwidths[i],
        )
        points, feats = _np_layer(_np_params(layer), len(layer.mlp), points, feats, c, nb, dens)
        outs.append((points, feats))
    return outs


def _randomised(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Xavier weights plus noise on every parameter (non-trivial norm scales and biases)."""
    torch.manual_seed(seed)
    for m in module.modules():
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.xavier_normal_(m.weight)
    with torch.no_grad():
        for prm in module.parameters():
            prm.add_(0.1 * torch.randn_like(prm))
    return module


def _by_points(points: np.ndarray, feats: np.ndarray) -> np.ndarray:
    """Features reordered by their points' (x, y, z): the order of the centres is free."""
    return feats[np.lexsort(points.T[::-1])]


ENCODER_PARAMETERS = 1_423_057
"""The released encoder's parameters (of DeformerNet's 1,466,836; the rest is the head)."""

REF_CFG = EncoderConfig(
    num_points=96, npoints=(32, 12), nsamples=(8, 10), mlps=((12, 10), (16,), (20,))
)


@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "grad"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_encoder_matches_an_independent_pointconv_reference(dtype, grad) -> None:
    """The whole encoder (its own FPS, kNN and KDE included) against the numpy reference, per
    layer and for the global feature, in float64 (to 1e-12) and float32 (to 1e-5 of the
    largest value), with gradients off (separate norm passes) and on (the folded first norm)."""
    enc = _randomised(PointConvEncoder(REF_CFG), seed=3).to(dtype).eval()
    for m in enc.modules():
        if isinstance(m, torch.nn.GroupNorm):
            assert m.eps == GN_EPS and m.num_groups == 1
    rng = np.random.default_rng(5)
    clouds = rng.uniform(-0.05, 0.05, (2, REF_CFG.num_points, 3))
    clouds[1, :, 2] *= 0.3  # a flatter second cloud: the densities differ between clouds
    x = torch.from_numpy(clouds).to(dtype)
    with torch.set_grad_enabled(grad):
        got = [(p.detach().double().numpy(), f.detach().double().numpy())
               for p, f in enc.layer_outputs(x)]  # fmt: skip
        glob = enc(x).detach().double().numpy()
    ref_enc = enc.double()
    tol = 1e-12 if dtype == torch.float64 else 1e-5  # measured: 6e-16 and 2e-7
    for b in range(2):
        ref = _np_encoder(ref_enc, clouds[b])
        for (rp, rf), (gp, gf) in zip(ref, got, strict=True):
            assert gp[b].shape == rp.shape and gf[b].shape == rf.shape
            np.testing.assert_allclose(np.sort(gp[b], 0), np.sort(rp, 0), atol=1e-6, rtol=0)
            err = np.abs(_by_points(gp[b], gf[b]) - _by_points(rp, rf)).max()
            assert err <= tol * max(1.0, np.abs(rf).max()), (b, rp.shape, err)
        err = np.abs(glob[b] - ref[-1][1].reshape(-1)).max()
        assert err <= tol * max(1.0, np.abs(ref[-1][1]).max()), (b, err)


@pytest.mark.parametrize("in_features", [3, 10])
@pytest.mark.parametrize("group_all", [False, True])
def test_layer_matches_the_independent_reference(in_features: int, group_all: bool) -> None:
    """One layer fed the reference's own geometry (centres, neighbours, densities), so that a
    difference is the layer's maths and not the sampling; wide features take the split-conv
    path (in_features > 8), narrow ones the concatenated one."""
    layer = _randomised(PointConvSetAbstraction(in_features, (12, 9), group_all=group_all), 7)
    layer = layer.double()
    rng = np.random.default_rng(in_features + 10 * group_all)
    b, n = 2, 40
    xyz = rng.uniform(0.0, 0.1, (b, n, 3))
    feats = xyz.copy() if in_features == 3 else rng.normal(size=(b, n, in_features))
    geo = [_np_geometry(xyz[i], None if group_all else 16, None if group_all else 7, 0.1)
           for i in range(b)]  # fmt: skip
    dens = torch.from_numpy(np.stack([g[2] for g in geo]))
    c = nb = None
    if not group_all:
        c = torch.from_numpy(np.stack([g[0] for g in geo]))
        nb = torch.from_numpy(np.stack([g[1] for g in geo]))
    for grad in (False, True):
        with torch.set_grad_enabled(grad):
            x = torch.from_numpy(xyz)
            f = x if in_features == 3 else torch.from_numpy(feats)  # xyz as features: aliased
            got_xyz, got = (t.detach().numpy() for t in layer(x, f, dens, c, nb))
        params = _np_params(layer)
        for i in range(b):
            ref_xyz, ref = _np_layer(params, 2, xyz[i], feats[i], geo[i][0], geo[i][1], geo[i][2])
            np.testing.assert_allclose(got_xyz[i], ref_xyz, rtol=0, atol=1e-12)
            np.testing.assert_allclose(got[i], ref, rtol=1e-9, atol=1e-9)


def test_released_encoder_shapes() -> None:
    """The DeformerNet encoder as released: 1024 points -> 512 centres x 32 neighbours, 64
    channels -> 128 x 64, 128 -> group-all, 256; WeightNet 3-8-8-16, DensityNet 1-16-8-1."""
    cfg = DeformerNetConfig().encoder
    assert cfg == EncoderConfig()
    assert (cfg.num_points, cfg.npoints, cfg.nsamples) == (1024, (512, 128), (32, 64))
    assert cfg.mlps == ((64,), (128,), (256,)) and cfg.bandwidths == (0.1, 0.2, 0.4)
    enc = PointConvEncoder(cfg).eval()
    widths = [(l.mlp[0].weight.shape, l.linear.weight.shape) for l in enc.layers]
    # First conv sees (offset, feature): 3 + 3 (xyz), 3 + 64, 3 + 128; the Linear 16 * C -> C.
    assert widths == [((64, 6), (64, 1024)), ((128, 67), (128, 2048)), ((256, 131), (256, 4096))]
    for layer in enc.layers:
        assert [m.weight.shape[::-1] for m in layer.weightnet.linears] == [(3, 8), (8, 8), (8, 16)]
        assert [m.weight.shape[::-1] for m in layer.densitynet.linears] == [
            (1, 16),
            (16, 8),
            (8, 1),
        ]
    x = torch.stack([_cloud(seed=0), _cloud(seed=1)])
    geom = compute_geometry(x, cfg)
    assert [tuple(c.shape) for c in geom.centers] == [(2, 512), (2, 128)]
    assert [tuple(n.shape) for n in geom.neighbors] == [(2, 512, 32), (2, 128, 64)]
    assert [tuple(d.shape) for d in geom.densities] == [(2, 1024), (2, 512), (2, 128)]
    with torch.no_grad():
        outs = enc.layer_outputs(x, geom)
    assert [(tuple(p.shape), tuple(f.shape)) for p, f in outs] == [
        ((2, 512, 3), (2, 512, 64)),
        ((2, 128, 3), (2, 128, 128)),
        ((2, 1, 3), (2, 1, 256)),
    ]
    # The encoder's share of the released model's 1,466,836 parameters (the rest is the head).
    model = DeformerNet(DeformerNetConfig())
    head = model.num_parameters - sum(p.numel() for p in model.encoder.parameters())
    assert sum(p.numel() for p in enc.parameters()) == 1_466_836 - head == ENCODER_PARAMETERS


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


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cpu_geometry_equals_the_tensor_path(dtype) -> None:
    """The CPU path (pairwise kernel + KD-tree) and the device path (one cdist, topk) give the
    same centres and neighbours and densities equal to float rounding, batched or not."""
    from deformernet.models.pointconv import _tensor_geometry

    cfg = EncoderConfig()
    x = torch.stack([_cloud(seed=s) for s in (11, 12)]).to(dtype)
    got = compute_geometry(x, cfg)
    host = x.double().numpy()
    order = np.stack([np.lexsort(h.T[::-1]) for h in host])
    c, n, d = _tensor_geometry(x, host, order, cfg)
    o = torch.from_numpy(order)
    bi = torch.arange(2).view(2, 1)
    c[0], n[0] = o[bi, c[0]], o[bi.unsqueeze(-1), n[0]]
    d0 = torch.empty_like(d[0])
    d0[bi, o] = d[0]
    d[0] = d0
    for a, b in zip(got.centers, c, strict=True):
        assert torch.equal(a, b)
    for a, b in zip(got.neighbors, n, strict=True):
        assert torch.equal(a, b)
    rtol = 1e-6 if dtype == torch.float32 else 1e-13  # measured: 2.2e-7 and ~1e-16
    for a, b in zip(got.densities, d, strict=True):
        assert a.dtype == dtype
        torch.testing.assert_close(a, b, rtol=rtol, atol=0)
