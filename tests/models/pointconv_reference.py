"""A plain-torch PointConv layer: the reference the layer's fast paths are checked against.

`reference_forward(layer, ...)` computes what `PointConvSetAbstraction.forward` computes, the
direct way: gather every (centre, neighbour) pair, concatenate offset and feature, each MLP
conv then GroupNorm(1, C) over the whole sample then ReLU, the density and weight nets, the
weighted sum over the neighbours, the last linear, its norm and ReLU. It has the signature of
`forward`, so `monkeypatch.setattr(PointConvSetAbstraction, "forward", reference_forward)` runs
a whole encoder through it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def _norm_relu(x: Tensor, norm: torch.nn.GroupNorm) -> Tensor:
    """GroupNorm(1, C) over every element of each sample of a channels-last tensor, ReLU."""
    b, c = x.shape[0], x.shape[-1]
    flat = x.reshape(b, -1, c).transpose(1, 2)  # [B, C, M]
    return F.group_norm(flat, 1, norm.weight, norm.bias, norm.eps).relu().transpose(1, 2)


def reference_forward(
    layer,  # type: ignore[no-untyped-def]
    xyz: Tensor,
    features: Tensor | None,
    density: Tensor,
    centers: Tensor | None = None,
    neighbors: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    b, n = xyz.shape[:2]
    inv = (1.0 / density.to(xyz.dtype)).unsqueeze(-1)  # [B, N, 1]
    if layer.group_all:
        new_xyz = xyz.mean(dim=1, keepdim=True)
        index = torch.arange(n).expand(b, 1, n)
    else:
        new_xyz = torch.stack([xyz[i, centers[i]] for i in range(b)])
        index = neighbors
    s, k = index.shape[1:]

    def gather(t: Tensor) -> Tensor:  # [B, N, C] -> [B, S, K, C]
        return torch.stack([t[i, index[i].reshape(-1)] for i in range(b)]).view(b, s, k, -1)

    offsets = gather(xyz) - new_xyz.unsqueeze(2)
    h = offsets if features is None else torch.cat([offsets, gather(features)], -1)
    for lin, norm in zip(layer.mlp, layer.mlp_norms, strict=True):
        h = _norm_relu(lin(h), norm).reshape(b, s, k, -1)
    grouped_inv = gather(inv)
    scale = grouped_inv / grouped_inv.amax(dim=2, keepdim=True)
    d_weight = layer.densitynet(scale.reshape(b, 1, s * k))  # [B, 1, S*K]
    weights = layer.weightnet(offsets.reshape(b, s * k, 3).transpose(1, 2)) * d_weight
    weights = weights.view(b, -1, s, k).transpose(1, 2)  # [B, S, W, K]
    conv = torch.matmul(weights, h).reshape(b, s, -1)  # weight-major, as `layer.linear` reads
    return new_xyz, _norm_relu(layer.linear(conv), layer.norm_linear)
