"""PointConv set abstraction with density weighting (Wu et al. 2019), as DeformerNet uses it.

Layout and maths follow the original ICRA 2022 code (`PointConvDensitySetAbstraction` with
GroupNorm; `tests/models/test_pointconv.py` checks it against an independent numpy reference written
from the paper, to 1e-12 in float64 and 1e-5 in float32),
with three deliberate changes:

* Geometry (FPS centres, kNN neighbours, kernel densities) depends only on coordinates, so it is
  computed once per cloud by :func:`compute_geometry` (in the data pipeline for training, see
  `deformernet.training.precompute`) instead of inside every forward pass. The original ran a
  Python-loop FPS and an O(N^2) density over all points in every layer of every step.
* Density: the same Gaussian kernel density estimate as the original (mean over all points of
  the layer's input cloud of exp(-d^2 / 2h^2) / 2.5h), computed once per cloud with the rest
  of the geometry (see `compute_geometry` for how, on the CPU and elsewhere). A
  kNN-truncated estimate was measured and rejected: the bandwidths (0.1-0.4 m) are as large
  as the objects while 32 neighbours lie within ~14 mm, so on a synthetic box view the
  kNN-only estimate varied by 1.4 % over the cloud against 48 % for the full one: the density
  weighting would carry almost no information.
* The DensityNet applies its final sigmoid. The original's loop tested `i == len(convs)`, which is
  never true, so it ended in a ReLU instead (unbounded density weights).

Layouts: the per-(centre, neighbour) features are channels-last ([B, S, K, C]); the narrow
WeightNet and DensityNet run channels-first ([B, C, S*K]). A 1x1 Conv2d is an `nn.Linear` (same
parameters, same Xavier fan-in/fan-out). Loops run over layers or over the clouds of a batch,
never over points.

Precision: in float32 the network amplifies rounding by ~1e3 (the DensityNet's last
GroupNorm(1, 1) normalises a map of nearly equal density ratios), so float32 outputs agree with
float64 to ~1e-4 and depend at that level on batch composition. Permutation invariance is
nevertheless exact, because `compute_geometry` puts every set in a canonical order.
"""

from __future__ import annotations

import os
import shutil
import time
import warnings
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from deformernet.geometry import farthest_point_sample
from deformernet.geometry.neighbors import knn_indices, pairwise_sq_distances
from deformernet.geometry.sampling import centroid_farthest_index
from deformernet.models import fused
from deformernet.models.config import EncoderConfig


class CloudGeometry(NamedTuple):
    """Coordinate-only quantities of a (batch of) cloud(s), one entry per layer.

    For sampled layer l: `centers[l]` [B, S_l] and `neighbors[l]` [B, S_l, K_l] index that
    layer's input points (the cloud for l=0, the previous layer's centres after). `densities[l]`
    [B, N_l] is the KDE of layer l's input points, for every layer including the group-all one.
    Without the batch axis it is one cloud's geometry (what the cache stores).
    """

    centers: tuple[Tensor, ...]
    neighbors: tuple[Tensor, ...]
    densities: tuple[Tensor, ...]

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> CloudGeometry:
        """Move to `device`; indices become int64, densities `dtype` (if given)."""
        return CloudGeometry(
            tuple(c.to(device=device, dtype=torch.long) for c in self.centers),
            tuple(n.to(device=device, dtype=torch.long) for n in self.neighbors),
            tuple(d.to(device=device, dtype=dtype) for d in self.densities),
        )


def stack_geometry(items: Sequence[CloudGeometry]) -> CloudGeometry:
    """Batch per-cloud geometries (the collate step); indices become int64."""
    return CloudGeometry(
        tuple(
            torch.stack([g.centers[i] for g in items]).long() for i in range(len(items[0].centers))
        ),
        tuple(
            torch.stack([g.neighbors[i] for g in items]).long()
            for i in range(len(items[0].neighbors))
        ),
        tuple(
            torch.stack([g.densities[i] for g in items]).float()
            for i in range(len(items[0].densities))
        ),
    )


def cat_geometry(items: Sequence[CloudGeometry]) -> CloudGeometry:
    """Concatenate batched geometries along the batch axis (e.g. current and goal clouds)."""
    return CloudGeometry(
        *(tuple(torch.cat(ts) for ts in zip(*f, strict=True)) for f in zip(*items, strict=True))
    )


def unbatch_geometry(geom: CloudGeometry, index: int) -> CloudGeometry:
    """One cloud's geometry out of a batch."""
    return CloudGeometry(
        tuple(c[index] for c in geom.centers),
        tuple(n[index] for n in geom.neighbors),
        tuple(d[index] for d in geom.densities),
    )


def _fps_indices(points: np.ndarray, n: int) -> np.ndarray:
    """FPS that does not depend on the order of the points.

    It starts from the point farthest from the centroid (computed in float64); after that FPS is
    greedy and deterministic. Exact ties only occur between duplicate points, whose choice does
    not change any coordinate. open3d returns the chosen set (in ascending index order), which
    is all the network needs: nothing downstream depends on the order of the centres.
    """
    return farthest_point_sample(points, n, start_index=centroid_farthest_index(points))


def _kde_(sq_dist: Tensor, bandwidth: float) -> Tensor:
    """Gaussian KDE from squared distances [B, N, M] -> [B, N] (the original's formula).

    Overwrites `sq_dist` (one 4 MB buffer fewer per call for a 1024-point cloud).
    """
    k = sq_dist.mul_(-0.5 / (bandwidth * bandwidth)).exp_()
    return k.mean(-1).div_(2.5 * bandwidth)


def _take_rows(x: Tensor, idx: Tensor) -> Tensor:
    """x [B, N, ...], idx [B, S] -> x[b, idx[b]] [B, S, ...]."""
    if x.shape[0] == 1:
        return x[0].index_select(0, idx[0]).unsqueeze(0)
    b = torch.arange(x.shape[0], device=x.device).unsqueeze(1)
    return x[b, idx]


def _knn(sq_rows: Tensor, k: int) -> Tensor:
    """Indices of the k smallest entries of each row [B, S, N] -> [B, S, k], ascending index.

    Which of several exactly equal distances is kept is arbitrary, but equal distances only
    arise from duplicate points, whose features are identical. Sorting each row makes the
    order of a neighbourhood canonical (see `compute_geometry`). CPU tensors (the tensor path
    run on the CPU: the benchmark's previous figure, tests) use numpy's introselect, ~3x
    faster than topk there.
    """
    if k == sq_rows.shape[-1]:
        return torch.arange(k, device=sq_rows.device).expand(*sq_rows.shape[:-1], k)
    if sq_rows.device.type == "cpu":
        part = np.sort(np.argpartition(sq_rows.numpy(), k - 1, axis=-1)[..., :k], axis=-1)
        return torch.from_numpy(part).long()
    return sq_rows.topk(k, dim=-1, largest=False, sorted=False).indices.sort(-1).values


@torch.no_grad()
def compute_geometry(xyz: Tensor, cfg: EncoderConfig) -> CloudGeometry:
    """FPS centres, kNN neighbours and KDE densities of every layer, from coordinates only.

    xyz: [B, N, 3] (or [N, 3] for one cloud, then the result has no batch axis).

    * Canonical order: the work is done on the cloud sorted by (x, y, z), centres and
      neighbourhoods come out in ascending order of that sort, and the first layer's indices
      are mapped back to the caller's order. Every sum in the network then runs over the
      same sequence of values whatever the input order, so permuting the input points gives
      bit-identical output. (Without this, float32 rounding differences of ~1e-7 were
      amplified to ~1e-4 by the DensityNet's final GroupNorm(1, 1), whose input has a tiny
      spread: neighbouring points have nearly equal densities.)
    * CPU tensors (the servo loop, the training cache): per cloud, the all-pairs squared
      distances of each layer's input from `geometry.neighbors.pairwise_sq_distances` (in the
      input's dtype) for the density, and the kNN from a KD-tree (`knn_indices`), 1.6-1.7x
      faster than the tensor path at batch 1 on this project's CPU. Other devices: one exact
      (`donot_use_mm`) distance matrix per cloud serves every layer (its sub-blocks give the
      later layers' distances) and `topk` gives the kNN. Both give the same centres and
      neighbours, and densities equal to float rounding (`tests/models/test_pointconv.py`).
    """
    single = xyz.dim() == 2
    if single:
        xyz = xyz.unsqueeze(0)
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz: expected [B, N, 3], got {tuple(xyz.shape)}")
    if xyz.shape[1] != cfg.num_points:
        raise ValueError(f"xyz: expected {cfg.num_points} points per cloud, got {xyz.shape[1]}")
    xyz = xyz.detach()
    if xyz.dtype not in (torch.float32, torch.float64):
        xyz = xyz.float()
    host = xyz.to("cpu", torch.float64).numpy()
    order_np = np.stack([np.lexsort(h.T[::-1]) for h in host])  # by x, then y, z
    if xyz.device.type == "cpu":
        centers, neighbors, densities = _host_geometry(xyz.numpy(), host, order_np, cfg)
    else:
        centers, neighbors, densities = _tensor_geometry(xyz, host, order_np, cfg)
    # Back to the caller's point order for what indexes the input cloud.
    b = xyz.shape[0]
    order = torch.from_numpy(order_np).to(xyz.device)
    bi = torch.arange(b, device=xyz.device).view(b, 1)
    centers[0] = order[bi, centers[0]]
    neighbors[0] = order[bi.unsqueeze(-1), neighbors[0]]
    dens0 = torch.empty_like(densities[0])
    dens0[bi, order] = densities[0]
    densities[0] = dens0
    geom = CloudGeometry(tuple(centers), tuple(neighbors), tuple(densities))
    return unbatch_geometry(geom, 0) if single else geom


def _host_geometry(
    pts: np.ndarray, host: np.ndarray, order: np.ndarray, cfg: EncoderConfig
) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
    """Per-layer (centres, neighbours, densities) [B, ...] in the sorted order, on the CPU."""
    levels = len(cfg.npoints)
    centers: list[list[np.ndarray]] = [[] for _ in range(levels)]
    neighbors: list[list[np.ndarray]] = [[] for _ in range(levels)]
    densities: list[list[Tensor]] = [[] for _ in range(levels + 1)]
    for p, h, o in zip(pts, host, order, strict=True):
        local, local_h = p[o], h[o]  # the layer's input: model dtype, and float64 for FPS/kNN
        for i, (s, k) in enumerate(zip(cfg.npoints, cfg.nsamples, strict=True)):
            idx = _fps_indices(local_h, s)  # ascending
            centers[i].append(idx)
            neighbors[i].append(knn_indices(local_h, local_h[idx], k))
            sq = torch.from_numpy(pairwise_sq_distances(local))
            densities[i].append(_kde_(sq, cfg.bandwidths[i]))
            local, local_h = local[idx], local_h[idx]
        sq = torch.from_numpy(pairwise_sq_distances(local))
        densities[levels].append(_kde_(sq, cfg.bandwidths[levels]))  # the group-all layer's
    return (
        [torch.from_numpy(np.stack(c)) for c in centers],
        [torch.from_numpy(np.stack(n)) for n in neighbors],
        [torch.stack(d) for d in densities],
    )


def _tensor_geometry(
    xyz: Tensor, host: np.ndarray, order_np: np.ndarray, cfg: EncoderConfig
) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
    """The same on xyz's device: one exact distance matrix per cloud, its sub-blocks after."""
    order = torch.from_numpy(order_np).to(xyz.device)
    pts = _take_rows(xyz, order)
    sq = torch.cdist(pts, pts, compute_mode="donot_use_mm_for_euclid_dist").square_()
    local = [h[o] for h, o in zip(host, order_np, strict=True)]  # each layer's input, per cloud
    centers, neighbors, densities = [], [], []
    for s, k, h in zip(cfg.npoints, cfg.nsamples, cfg.bandwidths, strict=False):
        idx_np = np.stack([_fps_indices(pts_l, s) for pts_l in local])  # ascending
        idx = torch.from_numpy(idx_np).to(xyz.device)
        rows = _take_rows(sq, idx)  # [B, S, N_l]: squared distances centre -> layer input
        neighbors.append(_knn(rows, k))
        centers.append(idx)
        densities.append(_kde_(sq, h))  # sq is not needed after this: overwritten
        sq = _take_rows(rows.transpose(1, 2), idx).transpose(1, 2)  # [B, S, S] among centres
        local = [pts_l[i] for pts_l, i in zip(local, idx_np, strict=True)]
    densities.append(_kde_(sq, cfg.bandwidths[-1]))  # the group-all layer's input
    return centers, neighbors, densities


def _gather(x: Tensor, idx: Tensor) -> Tensor:
    """Gather rows: x [B, N, C], idx [B, S, K] -> [B * S * K, C] (one contiguous row copy each).

    Returned flat (not as a view) so it can be accumulated into in place under autograd.
    """
    b, n, c = x.shape
    offset = (torch.arange(b, device=x.device) * n).view(b, 1, 1)
    return x.reshape(b * n, c).index_select(0, (idx + offset).reshape(-1))


def _norm_act(x: Tensor, norm: nn.GroupNorm, act: str = "relu") -> Tensor:
    """GroupNorm(1, C) over every non-batch element of a channels-last tensor, then activation.

    Viewed as [B, C, M, 1], a contiguous [..., C] tensor is channels-last-contiguous, which
    torch's native group_norm handles without a copy and returns in the same layout. The
    activation runs in place on group_norm's own output (its backward needs its input, not
    its output), never on a view of it, which autograd would have to copy back.
    """
    shape = x.shape
    if x.dim() > 2:
        x = x.reshape(shape[0], -1, 1, shape[-1]).permute(0, 3, 1, 2)
    y = F.group_norm(x, 1, norm.weight, norm.bias, norm.eps)
    if act == "relu":
        y.relu_()
    elif act == "sigmoid":
        y.sigmoid_()
    if len(shape) > 2:
        y = y.permute(0, 2, 3, 1).reshape(shape)
    return y


class _PointMLP(nn.Module):
    """Shared per-point MLP: 1x1 conv + GroupNorm(1, C) + activation per layer.

    Works channels-first ([B, C, M]): these nets are narrow (1-16 channels) over many points,
    where batched GEMMs along M and the contiguous group_norm kernel were ~1.3x faster,
    forward and backward, than channels-last. `baddbmm` rather than conv1d: oneDNN's 1x1
    conv was up to 5x slower whenever other processes loaded the CPU. Parameters are
    `nn.Linear`s, used as 1x1 convolutions.
    """

    def __init__(self, widths: Sequence[int], last_act: str = "relu") -> None:
        super().__init__()
        self.linears = nn.ModuleList(
            nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)
        )
        self.norms = nn.ModuleList(nn.GroupNorm(1, b) for b in widths[1:])
        self.last_act = last_act

    def forward(self, x: Tensor) -> Tensor:
        """x [B, C_in, M] -> [B, C_out, M]."""
        last = len(self.linears) - 1
        for i, (lin, norm) in enumerate(zip(self.linears, self.norms, strict=True)):
            b, _, m = x.shape
            bias = lin.bias.view(1, -1, 1).expand(b, -1, m)
            x = torch.baddbmm(bias, lin.weight.expand(b, -1, -1), x)
            x = F.group_norm(x, 1, norm.weight, norm.bias, norm.eps)
            if i == last and self.last_act == "sigmoid":
                x.sigmoid_()
            else:
                x.relu_()
        return x


class WeightNet(_PointMLP):
    """Continuous convolution weights from local offsets: 3 -> 8 -> 8 -> 16, ReLU throughout."""

    def __init__(self, in_dim: int = 3, out_dim: int = 16, hidden: Sequence[int] = (8, 8)) -> None:
        super().__init__((in_dim, *hidden, out_dim), last_act="relu")


class DensityNet(_PointMLP):
    """Inverse-density scale -> weight in (0, 1): 1 -> 16 -> 8 -> 1.

    Ends in a sigmoid, as PointConv intends; the original code never applied it (its test
    `i == len(self.mlp_convs)` is never true), so its density weights ended in a ReLU.
    """

    def __init__(self, hidden: Sequence[int] = (16, 8)) -> None:
        super().__init__((1, *hidden, 1), last_act="sigmoid")


_NARROW = 8  # input features up to this width are gathered raw (see forward)


class PointConvSetAbstraction(nn.Module):
    """One PointConv density set-abstraction layer (sampled, or group-all when `group_all`).

    Three paths for the first conv + GroupNorm + ReLU, one function (float rounding aside;
    tests/models/test_fused.py and test_speed_model.py check each against a plain reference):

    * training (gradients on), narrow inputs: the norm folded into the conv
      (`_first_conv_norm_relu`, ~1.2x the training samples/s on 2 cores);
    * inference on the CPU with numba, sampled layers with a one-width MLP: the kernel of
      `models.fused` (one pass that writes the [S*K, C] features; faster batch-1 steps);
    * otherwise the conv, then the norm as its own pass (under no_grad the folded form measured
      ~4 % slower). docs/performance.md has the measurements.
    """

    def __init__(
        self,
        in_features: int,
        mlp: Sequence[int],
        group_all: bool,
        weightnet_hidden: Sequence[int] = (8, 8),
        weightnet_out: int = 16,
        densitynet_hidden: Sequence[int] = (16, 8),
    ) -> None:
        super().__init__()
        self.in_features = in_features
        self.group_all = group_all
        widths = (3 + in_features, *mlp)
        self.mlp = nn.ModuleList(
            nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)
        )
        self.mlp_norms = nn.ModuleList(nn.GroupNorm(1, b) for b in mlp)
        self.weightnet = WeightNet(3, weightnet_out, weightnet_hidden)
        self.densitynet = DensityNet(densitynet_hidden)
        self.linear = nn.Linear(weightnet_out * mlp[-1], mlp[-1])
        self.norm_linear = nn.GroupNorm(1, mlp[-1])

    def _first_conv_norm_relu(self, offsets: Tensor, raw: Tensor | None) -> Tensor:
        """First 1x1 conv + GroupNorm(1, C) + ReLU on narrow inputs, as ONE GEMM and a ReLU.

        The conv input A = [offset, raw feature] has only 3-6 columns, so the norm statistics
        of h = A W^T + b follow from A's first and second moments (a few KB, in float64):
        per cloud, mean(h_c) = m_A . W_c + b_c and E[h_c^2] = W_c M_A W_c^T + 2 b_c m_A . W_c
        + b_c^2. The norm's scale and shift then fold into the GEMM's weights and bias, so the
        [S*K, C] tensor is written once and rectified in place instead of passing through a
        bias copy, the GEMM, the norm's statistics and normalisation, and the ReLU.
        Same function as `_first_conv` then `_norm_act` (float rounding aside).
        """
        first, norm = self.mlp[0], self.mlp_norms[0]
        b, s, k = offsets.shape[:3]
        cols = [offsets.reshape(b, s * k, 3)]
        if raw is not None:
            cols.append(raw.reshape(b, s * k, -1).to(offsets.dtype))
        a = torch.cat([*cols, offsets.new_ones(b, s * k, 1)], 2)  # [B, R, D + 1]
        w1 = torch.cat([first.weight, first.bias.unsqueeze(1)], 1)  # [C, D + 1]
        a64, w64 = a.double(), w1.double()
        moments = a64.transpose(1, 2) @ a64 / (s * k)  # [B, D+1, D+1]; last row: means
        means = moments[:, -1] @ w64.t()  # [B, C]: mean of every channel of h
        second = ((w64 @ moments) * w64).sum(-1)  # [B, C]: E[h_c^2]
        mu = means.mean(1, keepdim=True)
        var = (second.mean(1, keepdim=True) - mu * mu).clamp_min(0.0)
        scale = norm.weight.double() * (var + norm.eps).rsqrt()  # [B, C]
        shift = norm.bias.double() - mu * scale
        w_eff = w64.unsqueeze(0) * scale.unsqueeze(2)  # [B, C, D+1]
        w_eff[:, :, -1] += shift
        h = torch.bmm(a, w_eff.to(a.dtype).transpose(1, 2))  # [B, R, C]
        return h.relu_().view(b, s, k, -1)

    def _first_conv(
        self,
        offsets: Tensor,
        features: Tensor | None,
        neighbors: Tensor | None,
        grouped_features: Tensor | None,
    ) -> Tensor:
        """The first 1x1 conv on concat(offset, feature) of every (centre, neighbour), flat.

        Narrow features (the first layer's xyz) are gathered and concatenated as in the
        original: one GEMM whose backward needs no scatter. For wide features the conv is
        split (it is linear): the feature half runs on the N input points once and is then
        gathered, instead of on the S * K gathered copies, and the offset half is accumulated
        into it in place. `neighbors` None means group-all (features already aligned).
        """
        first = self.mlp[0]
        flat_off = offsets.reshape(-1, 3)
        if features is None:
            return torch.addmm(first.bias, flat_off, first.weight.t())
        if self.in_features <= _NARROW:
            if neighbors is None:
                raw = features.reshape(-1, features.shape[-1])
            else:
                raw = (
                    grouped_features
                    if grouped_features is not None
                    else _gather(features, neighbors)
                )
            return torch.addmm(
                first.bias,
                torch.cat([flat_off, raw.reshape(flat_off.shape[0], -1)], 1),
                first.weight.t(),
            )
        w_xyz, w_feat = first.weight[:, :3], first.weight[:, 3:]
        if neighbors is None:
            grouped = F.linear(features.reshape(-1, features.shape[-1]), w_feat, first.bias)
        else:
            grouped = _gather(F.linear(features, w_feat, first.bias), neighbors)
        dt = grouped.dtype  # differs from the weights' under autocast
        return grouped.addmm_(flat_off.to(dt), w_xyz.t().to(dt))

    def _fused_ok(self, xyz: Tensor) -> bool:
        """Whether this call takes the fused inference kernel (see the class docstring)."""
        return (
            not torch.is_grad_enabled()
            and not self.group_all
            and len(self.mlp) == 1
            and xyz.device.type == "cpu"
            and xyz.dtype in (torch.float32, torch.float64)
            and not torch.is_autocast_enabled("cpu")
            and not torch.jit.is_tracing()
            and not torch.compiler.is_compiling()
            and fused.available()
        )

    def _fused_first_conv(
        self, xyz: Tensor, features: Tensor | None, offsets: Tensor, neighbors: Tensor
    ) -> Tensor:
        """First conv + GroupNorm + ReLU [B, S, K, C] through `models.fused` (inference)."""
        first, norm = self.mlp[0], self.mlp_norms[0]
        if features is None:
            per_point = first.bias.expand(xyz.shape[0], xyz.shape[1], -1)
        else:
            per_point = F.linear(features, first.weight[:, 3:], first.bias)
        return fused.first_conv_norm_relu(
            per_point, first.weight[:, :3], offsets, neighbors, norm.weight, norm.bias, norm.eps
        )

    def forward(
        self,
        xyz: Tensor,
        features: Tensor | None,
        density: Tensor,
        centers: Tensor | None = None,
        neighbors: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """xyz [B, N, 3], features [B, N, C] -> (new_xyz [B, S, 3], new_features [B, S, C'])."""
        b = xyz.shape[0]
        fold = torch.is_grad_enabled()
        inv_density = (1.0 / density.to(xyz.dtype)).unsqueeze(-1)  # [B, N, 1]
        if self.group_all:
            new_xyz = xyz.mean(dim=1, keepdim=True)  # the original centres group-all on the mean
            offsets = (xyz - new_xyz).unsqueeze(1)  # [B, 1, N, 3]
            grouped_inv = inv_density.unsqueeze(1)  # [B, 1, N, 1]
            if fold and (features is None or self.in_features <= _NARROW):
                raw = None if features is None else features.unsqueeze(1)
                h = self._first_conv_norm_relu(offsets, raw)
            else:
                h = self._first_conv(offsets, features, None, None)
        else:
            if centers is None or neighbors is None:
                raise ValueError("a sampled layer needs centers and neighbors")
            new_xyz = _take_rows(xyz, centers)
            grouped_xyz = _gather(xyz, neighbors).view(*neighbors.shape, 3)
            offsets = grouped_xyz - new_xyz.unsqueeze(2)  # [B, S, K, 3]
            grouped_inv = _gather(inv_density, neighbors).view(*neighbors.shape, 1)
            if self._fused_ok(xyz):
                h = self._fused_first_conv(xyz, features, offsets, neighbors)
            elif fold and (features is None or self.in_features <= _NARROW):
                raw = None
                if features is not None:
                    raw = grouped_xyz if features is xyz else _gather(features, neighbors)
                h = self._first_conv_norm_relu(offsets, raw)
            else:
                h = self._first_conv(
                    offsets, features, neighbors, grouped_xyz if features is xyz else None
                )
        s, k = offsets.shape[1], offsets.shape[2]
        if h.dim() == 2:  # the unfolded path: the norm as its own pass
            h = _norm_act(h.view(b, s, k, -1), self.mlp_norms[0])
        for lin, norm in zip(self.mlp[1:], self.mlp_norms[1:], strict=True):
            h = _norm_act(lin(h), norm)
        # Density scale: inverse density relative to the neighbourhood's maximum (constants of
        # the KDE cancel here), through the DensityNet.
        scale = grouped_inv / grouped_inv.amax(dim=2, keepdim=True)
        d_weight = self.densitynet(scale.reshape(b, 1, s * k))  # [B, 1, S*K]
        off_cf = offsets.reshape(b, s * k, 3).transpose(1, 2).contiguous()
        # (h * d)^T W == h^T (d * W): scale the 16 weight channels, not the C features.
        weights = self.weightnet(off_cf) * d_weight  # [B, 16, S*K]
        weights = weights.view(b, -1, s, k).transpose(1, 2).contiguous()  # [B, S, 16, K]
        # W^T h ([B, S, 16, C]) rather than the original's h^T W ([B, S, C, 16]): both matmul
        # gradients then come out in h's own layout (a transposed gradient made the ReLU
        # backward 8x slower). So `self.linear` reads its 16*C inputs weight-major (w * C + c)
        # where the original read them channel-major (c * 16 + w): a fixed permutation of the
        # same parameters (see `original_linear_weight`).
        conv = torch.matmul(weights, h).reshape(b, s, -1)
        out = self.linear(conv)
        return new_xyz, _norm_act(out, self.norm_linear)


def original_linear_weight(layer: PointConvSetAbstraction) -> Tensor:
    """The layer's Linear weight in the original code's column order (c * 16 + w)."""
    w = layer.linear.weight
    c = layer.norm_linear.num_channels
    return w.view(w.shape[0], -1, c).transpose(1, 2).reshape(w.shape[0], -1)


class PointConvEncoder(nn.Module):
    """The shared DeformerNet encoder: a cloud [B, N, 3] (metres) -> global feature [B, C]."""

    def __init__(self, cfg: EncoderConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or EncoderConfig()
        layers = []
        in_features = 3 if self.cfg.xyz_as_features else 0
        n_sampled = len(self.cfg.npoints)
        for i, mlp in enumerate(self.cfg.mlps):
            layers.append(
                PointConvSetAbstraction(
                    in_features,
                    mlp,
                    group_all=i == n_sampled,
                    weightnet_hidden=self.cfg.weightnet_hidden,
                    weightnet_out=self.cfg.weightnet_out,
                    densitynet_hidden=self.cfg.densitynet_hidden,
                )
            )
            in_features = mlp[-1]
        self.layers = nn.ModuleList(layers)

        self._compiled: CompiledFunction | None = None

    def compute_geometry(self, xyz: Tensor) -> CloudGeometry:
        """On-the-fly geometry for new clouds (inference); training precomputes it."""
        return compute_geometry(xyz, self.cfg)

    def forward(self, xyz: Tensor, geometry: CloudGeometry | None = None) -> Tensor:
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz: expected [B, N, 3], got {tuple(xyz.shape)}")
        if geometry is None:
            geometry = self.compute_geometry(xyz)
        if self._compiled is not None:
            return self._compiled(xyz, geometry)
        return self.encode_features(xyz, geometry)

    def set_compiled(self, enabled: bool, dynamic: bool | None = None) -> None:
        """Run `encode_features` through torch.compile (see `CompiledFunction`) or eagerly."""
        self._compiled = (
            CompiledFunction(self.encode_features, dynamic=dynamic) if enabled else None
        )

    @property
    def compiled(self) -> CompiledFunction | None:
        return self._compiled

    def _layer(
        self, i: int, xyz: Tensor, features: Tensor | None, geometry: CloudGeometry
    ) -> tuple[Tensor, Tensor]:
        """Layer i on (points, features): a sampling layer with its precomputed centres and
        neighbours, the group-all layer with its densities only."""
        layer = self.layers[i]
        if i < len(self.cfg.npoints):
            return layer(
                xyz, features, geometry.densities[i], geometry.centers[i], geometry.neighbors[i]
            )
        return layer(xyz, features, geometry.densities[i])

    def encode_features(self, xyz: Tensor, geometry: CloudGeometry) -> Tensor:
        """The layers on a cloud with its geometry: tensor maths only (what torch.compile sees)."""
        features = xyz if self.cfg.xyz_as_features else None
        for i in range(len(self.layers)):
            xyz, features = self._layer(i, xyz, features, geometry)
        return features.reshape(features.shape[0], -1)

    def layer_outputs(
        self, xyz: Tensor, geometry: CloudGeometry | None = None
    ) -> list[tuple[Tensor, Tensor]]:
        """(points [B, S_l, 3], features [B, S_l, C_l]) after every layer, for dense heads.

        The same layers as `encode_features` (always eager); the last entry is the group-all
        layer's (one point, the cloud's mean, with the global feature `forward` returns).
        """
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz: expected [B, N, 3], got {tuple(xyz.shape)}")
        if geometry is None:
            geometry = self.compute_geometry(xyz)
        features = xyz if self.cfg.xyz_as_features else None
        out: list[tuple[Tensor, Tensor]] = []
        for i in range(len(self.layers)):
            xyz, features = self._layer(i, xyz, features, geometry)
            out.append((xyz, features))
        return out


def compile_unavailable_reason() -> str | None:
    """Why torch.compile's CPU backend (inductor, it emits C++) cannot run here; None if it can."""
    if not hasattr(torch, "compile"):
        return "this torch build has no torch.compile"
    cxx = os.environ.get("CXX")
    if cxx and shutil.which(cxx):
        return None
    if any(shutil.which(c) for c in ("g++", "c++", "clang++")):
        return None
    return "no C++ compiler found (inductor needs g++/clang++ on PATH, or CXX)"


class CompiledFunction:
    """`torch.compile(fn)` that falls back to `fn` for good if compiling fails.

    Compilation happens on the first call of each new input shape (the cost is paid there, see
    `compile_seconds`); a failure (no compiler, an unsupported op) is reported once as a warning
    and the eager function is used from then on, so callers never depend on a compiler.
    """

    def __init__(self, fn: Callable[..., Tensor], dynamic: bool | None = None) -> None:
        self.eager = fn
        self.failure: str | None = compile_unavailable_reason()
        self.compile_seconds = 0.0
        self._fn = None if self.failure else torch.compile(fn, dynamic=dynamic)
        self._seen: set[tuple] = set()
        if self.failure:
            warnings.warn(
                f"torch.compile unavailable, running eagerly: {self.failure}", stacklevel=2
            )

    @property
    def active(self) -> bool:
        return self._fn is not None

    def __call__(self, *args: object) -> Tensor:
        if self._fn is None:
            return self.eager(*args)
        key = tuple(tuple(a.shape) for a in args if isinstance(a, Tensor))
        first = key not in self._seen
        t0 = time.perf_counter()
        try:
            out = self._fn(*args)
        except Exception as exc:  # compile/codegen failure: run eagerly from now on
            self.failure = f"{type(exc).__name__}: {str(exc).strip().splitlines()[0][:300]}"
            self._fn = None
            warnings.warn(f"torch.compile failed, running eagerly: {self.failure}", stacklevel=2)
            return self.eager(*args)
        if first:
            self._seen.add(key)
            self.compile_seconds += time.perf_counter() - t0
        return out


def xavier_init_(module: nn.Module) -> None:
    """Xavier-normal weights and zero biases for every Linear (the original's `weights_init`)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_normal_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


__all__ = [
    "CloudGeometry",
    "CompiledFunction",
    "compile_unavailable_reason",
    "DensityNet",
    "PointConvEncoder",
    "PointConvSetAbstraction",
    "WeightNet",
    "cat_geometry",
    "compute_geometry",
    "original_linear_weight",
    "stack_geometry",
    "unbatch_geometry",
    "xavier_init_",
]
