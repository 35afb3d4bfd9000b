"""All-pairs squared distances and k nearest neighbours of small clouds, on the CPU.

The PointConv encoder needs, per layer, the squared distances between every pair of its input
points (for the kernel density) and the k nearest input points of every centre. At batch 1 on
the CPU the general-purpose tensor kernels were most of the cost of a servo step's geometry
(`torch.cdist` in its exact mode ~2.4 ms and a numpy `argpartition` over 512 x 1024 rows
~2.9 ms of ~10 ms, 1024 points), so:

* `pairwise_sq_distances` computes `(dx^2 + dy^2) + dz^2` row by row in the input's dtype; with
  numba (the optional `fast` extra) one compiled loop that the compiler vectorises (~20x faster
  than the exact `cdist` here), else numpy broadcasting (the same formula and result);
* `knn_indices` asks a KD-tree (exact, float64: pykdtree with the `fast` extra, its queries
  on OpenMP threads: 1.6x faster here than scipy's `cKDTree` on 2 cores, the fallback) for
  the k nearest points and returns them in ascending index order, so a neighbourhood's order
  does not depend on distances.
"""

from __future__ import annotations

import functools

import numpy as np

from deformernet.geometry.jit import numba_kernel

# scipy loads on first use, as in `sampling`: every command's --help imports the models.


@numba_kernel
def _numba_pairwise(numba):  # type: ignore[no-untyped-def]
    """The compiled kernel (None without numba)."""

    @numba.njit(nogil=True, boundscheck=False, cache=True)
    def rows(x, y, z, out):  # type: ignore[no-untyped-def]
        n = x.shape[0]
        for i in range(n):
            xi, yi, zi = x[i], y[i], z[i]
            for j in range(n):
                dx, dy, dz = x[j] - xi, y[j] - yi, z[j] - zi
                out[i, j] = (dx * dx + dy * dy) + dz * dz
        return out

    return rows


def pairwise_sq_distances(points: np.ndarray) -> np.ndarray:
    """(N, N) squared distances of an (N, 3) float32/float64 array, in its dtype.

    Exactly symmetric with a zero diagonal; each entry is `(dx^2 + dy^2) + dz^2` rounded in the
    input's precision (the same with or without numba).
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected (N, 3), got {p.shape}")
    if p.dtype not in (np.float32, np.float64):
        p = p.astype(np.float64)
    x, y, z = (np.ascontiguousarray(c) for c in p.T)
    kernel = _numba_pairwise()
    if kernel is not None:
        return kernel(x, y, z, np.empty((len(p), len(p)), p.dtype))
    dx, dy, dz = (c[None, :] - c[:, None] for c in (x, y, z))
    return (dx * dx + dy * dy) + dz * dz


@functools.cache
def _pykdtree():  # type: ignore[no-untyped-def]
    """pykdtree's KDTree class, or None (it is in the optional `fast` extra)."""
    try:
        from pykdtree.kdtree import KDTree
    except ImportError:
        return None
    return KDTree


def knn_indices(points: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """(Q, k) indices of the k points of `points` (N, 3) nearest each query, ascending index.

    Exact (float64 KD-tree): pykdtree where it is installed (the `fast` extra; its queries run
    on OpenMP threads, `OMP_NUM_THREADS`), else scipy's cKDTree; both return the same sets.
    Which of several exactly equal distances is kept is decided by the tree, deterministically
    for the same input; equal distances almost only arise from duplicate points, whose
    coordinates (and so every feature built from them) are identical.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    q = np.ascontiguousarray(queries, dtype=np.float64)
    if not 1 <= k <= len(pts):
        raise ValueError(f"k: must be in 1..{len(pts)} (the points), got {k}")
    if k == len(pts):
        return np.broadcast_to(np.arange(k), (len(q), k)).copy()
    tree = _pykdtree()
    if tree is not None:
        idx = tree(pts).query(q, k=k)[1].astype(np.int64).reshape(len(q), k)
    else:
        from scipy.spatial import cKDTree

        idx = cKDTree(pts).query(q, k=k)[1].reshape(len(q), k)
    idx.sort(axis=1)
    return idx.astype(np.int64, copy=False)


__all__ = ["knn_indices", "pairwise_sq_distances"]
