"""Inference kernels of a sampled PointConv layer: its first conv, GroupNorm and ReLU as one
pass that writes the [S*K, C] features once (numba, CPU).

Why: at batch 1 the encoder's cost is passes over that tensor (4 MB per layer and cloud for
the default architecture): the first conv's bias copy and output, the GroupNorm's statistics
pass and normalised copy, the ReLU. Here the statistics come from the N input points and the
offsets (no pass over the tensor), and one kernel writes the normalised, rectified features.
Inference only: training keeps the tensor path (the variants measured: docs/performance.md).

The maths is that of `PointConvSetAbstraction.forward` (inference), rearranged exactly:

* The first 1x1 conv on concat(offset, feature) is linear, so its pre-activation is
  h[s, k] = P[n(s, k)] + Wo o(s, k): a per-point term P = feature Wf^T + b ([N, C], on the
  N input points) plus the offset term (Wo: the conv's three offset columns).
* GroupNorm(1, C) needs the mean and variance of h over all (s, k, c). They follow from
  per-point sums and the offsets alone, in float64: with cnt_j how often point j is a
  neighbour and Q = P Wo ([N, 3]),
  sum h = sum_j cnt_j sum_c P_jc + (sum_r o_r) . (sum_c Wo_c),
  sum h^2 = sum_j cnt_j |P_j|^2 + 2 sum_r Q[n_r] . o_r + sum_r o_r^T (Wo^T Wo) o_r.
  The norm's scale a and shift then fold into P and Wo (h a + shift = (P a + shift)[n] +
  (Wo a) o), so the kernel only gathers, adds and rectifies.

Results equal the tensor path to float rounding (`tests/models/test_fused.py`). Without numba
(the optional `fast` extra) `available()` is False and the layer keeps its tensor path.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from deformernet.geometry.jit import numba_kernel


@numba_kernel
def _kernel(numba):  # type: ignore[no-untyped-def]
    """The compiled kernel (None without numba)."""

    @numba.njit(nogil=True, boundscheck=False, cache=True)
    def first_layer(p, wo, off, nbr, gamma, beta, eps, out):  # type: ignore[no-untyped-def]
        # out[b, s, k] = relu(GroupNorm(1, C)(p[b, nbr[b, s, k]] + off[b, s, k] wo^T));
        # p [B, N, C], wo [C, 3], off [B, S, K, 3], nbr [B, S, K], out [B, S, K, C]
        nb, ns, nk = nbr.shape
        n, nc = p.shape[1], p.shape[2]
        ws = np.zeros(3)
        g = np.zeros((3, 3))  # Wo^T Wo
        for c in range(nc):
            for a in range(3):
                ws[a] += wo[c, a]
                for e in range(3):
                    g[a, e] += np.float64(wo[c, a]) * wo[c, e]
        q = np.empty((n, 3))  # p Wo
        rs, sq = np.empty(n), np.empty(n)  # row sums of p and of p^2
        p_n = np.empty((n, nc), p.dtype)  # p and Wo with the norm folded in
        wo_n = np.empty((3, nc), p.dtype)
        for b in range(nb):
            # The norm's statistics over every (s, k, c), in float64, from the points.
            for j in range(n):
                a1 = a2 = q0 = q1 = q2 = 0.0
                for c in range(nc):
                    v = np.float64(p[b, j, c])
                    a1 += v
                    a2 += v * v
                    q0 += v * wo[c, 0]
                    q1 += v * wo[c, 1]
                    q2 += v * wo[c, 2]
                rs[j], sq[j], q[j, 0], q[j, 1], q[j, 2] = a1, a2, q0, q1, q2
            t1 = t2 = 0.0
            for s in range(ns):
                for k in range(nk):
                    j = nbr[b, s, k]
                    o0 = np.float64(off[b, s, k, 0])
                    o1 = np.float64(off[b, s, k, 1])
                    o2 = np.float64(off[b, s, k, 2])
                    t1 += rs[j] + o0 * ws[0] + o1 * ws[1] + o2 * ws[2]
                    t2 += (
                        sq[j]
                        + 2.0 * (q[j, 0] * o0 + q[j, 1] * o1 + q[j, 2] * o2)
                        + o0 * (g[0, 0] * o0 + g[0, 1] * o1 + g[0, 2] * o2)
                        + o1 * (g[1, 0] * o0 + g[1, 1] * o1 + g[1, 2] * o2)
                        + o2 * (g[2, 0] * o0 + g[2, 1] * o1 + g[2, 2] * o2)
                    )
            count = ns * nk * nc
            mean = t1 / count
            var = max(t2 / count - mean * mean, 0.0)
            inv = 1.0 / np.sqrt(var + eps)
            for c in range(nc):
                a = np.float64(gamma[c]) * inv
                shift = np.float64(beta[c]) - mean * a
                for j in range(n):
                    p_n[j, c] = p[b, j, c] * a + shift
                for e in range(3):
                    wo_n[e, c] = wo[c, e] * a
            # One pass: gather, add the offset term, rectify.
            for s in range(ns):
                for k in range(nk):
                    pr, r = p_n[nbr[b, s, k]], out[b, s, k]
                    o0, o1, o2 = off[b, s, k, 0], off[b, s, k, 1], off[b, s, k, 2]
                    for c in range(nc):
                        v = pr[c] + o0 * wo_n[0, c] + o1 * wo_n[1, c] + o2 * wo_n[2, c]
                        r[c] = v if v > 0 else 0
        return out

    return first_layer


def available() -> bool:
    """Whether the fused kernel can run here (numba installed)."""
    return _kernel() is not None


def first_conv_norm_relu(
    per_point: Tensor,
    w_offset: Tensor,
    offsets: Tensor,
    neighbors: Tensor,
    weight: Tensor,
    bias: Tensor,
    eps: float,
) -> Tensor:
    """relu(GroupNorm(1, C)(per_point[neighbors] + offsets Wo^T)) -> [B, S, K, C], in one pass.

    per_point [B, N, C], w_offset [C, 3] (Wo), offsets [B, S, K, 3], neighbors [B, S, K]
    (int64), the norm's weight, bias and eps: CPU tensors of one float dtype. The statistics
    come from the closed form in the module docstring (float64); needs numba (`available()`).
    Inference only: the result carries no gradient.
    """
    kernel = _kernel()
    if kernel is None:
        raise RuntimeError("the fused PointConv kernel needs numba (pip install deformernet[fast])")
    dt = per_point.dtype
    b, s, k = neighbors.shape
    out = torch.empty(b, s, k, per_point.shape[2], dtype=dt)
    kernel(
        per_point.detach().contiguous().numpy(),
        w_offset.detach().to(dt).contiguous().numpy(),
        offsets.detach().to(dt).contiguous().numpy(),
        neighbors.contiguous().numpy(),
        weight.detach().to(dt).contiguous().numpy(),
        bias.detach().to(dt).contiguous().numpy(),
        float(eps),
        out.numpy(),
    )
    return out


__all__ = ["available", "first_conv_norm_relu"]
