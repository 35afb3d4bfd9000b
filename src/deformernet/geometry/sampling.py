"""Farthest point sampling through open3d (the original's Python loop was its bottleneck)."""

from __future__ import annotations

import numpy as np

from deformernet.geometry.jit import numba_kernel
from deformernet.geometry.validation import check_cloud

# open3d (with its web-viewer dependencies) and scipy take ~1.5 s to import: they load on first
# use, so that every command's --help (which imports this module through the configs) is fast.


def _pad(idx: np.ndarray, n: int) -> np.ndarray:
    """`idx` repeated cyclically to exactly `n` entries: FPS over a cloud with fewer than `n`
    distinct points (a small object seen by few pixels, padded to 1024 by repetition) selects
    each distinct point once, and batches need the same count for every cloud."""
    if len(idx) >= n:
        return idx
    return np.concatenate([idx, idx[np.arange(n - len(idx)) % len(idx)]])


@numba_kernel
def _fps_kernel(numba):  # type: ignore[no-untyped-def]
    """The blocked exact FPS kernel of `farthest_point_sample` (None without numba)."""

    @numba.njit(nogil=True, boundscheck=False, cache=True)
    def blocked_fps(x, y, z, orig, inv, n, start, block):  # type: ignore[no-untyped-def]
        m = x.shape[0]
        nb = (m + block - 1) // block
        box = np.empty((nb, 6))
        for b in range(nb):
            a, e = b * block, min(b * block + block, m)
            box[b, 0], box[b, 1], box[b, 2] = x[a:e].min(), y[a:e].min(), z[a:e].min()
            box[b, 3], box[b, 4], box[b, 5] = x[a:e].max(), y[a:e].max(), z[a:e].max()
        dist = np.full(m, np.inf)
        bmax = np.full(nb, np.inf)  # largest distance in each block ...
        barg = orig[::block].copy()  # ... at the lowest original index
        sel = np.empty(n, np.int64)
        far = start
        for i in range(n):
            sel[i] = orig[far]
            sx, sy, sz = x[far], y[far], z[far]
            for b in range(nb):
                ex = max(box[b, 0] - sx, 0.0, sx - box[b, 3])
                ey = max(box[b, 1] - sy, 0.0, sy - box[b, 4])
                ez = max(box[b, 2] - sz, 0.0, sz - box[b, 5])
                # Lower bound on the block's distances to the sample, with a margin far
                # above float64 rounding: no minimum can change in a skipped block.
                if ((ex * ex + ey * ey) + ez * ez) * (1.0 - 1e-9) >= bmax[b]:
                    continue
                a, e = b * block, min(b * block + block, m)
                best, arg = -1.0, orig[a]
                for j in range(a, e):
                    dx, dy, dz = x[j] - sx, y[j] - sy, z[j] - sz
                    d = (dx * dx + dy * dy) + dz * dz  # open3d's (Eigen's) order
                    if d < dist[j]:
                        dist[j] = d
                    if dist[j] > best or (dist[j] == best and orig[j] < arg):
                        best, arg = dist[j], orig[j]
                bmax[b], barg[b] = best, arg
            best, arg = 0.0, -1  # open3d: the first index with the largest distance
            for b in range(nb):  # (none above 0: it keeps the previous one)
                v = bmax[b]
                if v > best or (v == best and arg >= 0 and barg[b] < arg):
                    best, arg = v, barg[b]
            if arg >= 0:
                far = inv[arg]
        return sel

    return blocked_fps


def farthest_point_sample(cloud: np.ndarray, n: int, start_index: int = 0) -> np.ndarray:
    """Return the indices of `n` farthest-point samples of `cloud`, deterministic given the start.

    Clouds with fewer than `n` points are padded by repeating points (FPS order first), so the
    result always has exactly `n` indices; callers that need distinct points check the size.
    """
    pts = check_cloud(cloud, "cloud")
    if n <= 0:
        raise ValueError(f"n: must be positive, got {n}")
    m = pts.shape[0]
    if m <= n:
        idx = np.arange(m)
        if m < n:
            idx = np.concatenate([idx, idx[np.arange(n - m) % m]])
        return idx
    # With numba (optional): open3d's FarthestPointDownSample re-implemented exactly (same
    # float64 distances (dx^2 + dy^2) + dz^2, same start, same first-maximum tie-break, the set
    # in ascending index order as open3d's SelectByIndex returns it), skipping every 64-point
    # block of a Morton (z-order) sort whose bounding box lies farther from the new sample than
    # the block's largest distance: no distance there can decrease. Checked equal to open3d
    # (tests/sim/test_speed_sim.py); 2-7x faster on the camera's 1-9k point clouds. The kernel
    # compiles on first use (cached on disk by numba when the package folder is writable).
    kernel = _fps_kernel()
    if kernel is not None:
        if not 0 <= start_index < m:
            raise ValueError(f"start_index: must be in [0, {m}), got {start_index}")
        lo = pts.min(axis=0)
        span = max(float((pts.max(axis=0) - lo).max()), 1e-300)
        q = np.minimum(((pts - lo) * (1024 / span)).astype(np.int64), 1023).astype(np.uint64)
        code = np.zeros(m, np.uint64)
        for axis in range(3):  # interleave the 10-bit cell coordinates (Morton code)
            v = q[:, axis]
            for shift, mask in ((16, 0x30000FF), (8, 0x300F00F), (4, 0x30C30C3), (2, 0x9249249)):
                v = (v | (v << np.uint64(shift))) & np.uint64(mask)
            code |= v << np.uint64(axis)
        order = np.argsort(code, kind="stable")
        inv = np.empty_like(order)
        inv[order] = np.arange(m)
        p = pts[order].T.copy()
        sel = kernel(p[0], p[1], p[2], order, inv, n, int(inv[start_index]), 64)
        return _pad(np.unique(sel), n)  # ascending; a point chosen twice counts once
    import open3d as o3d
    from scipy.spatial import cKDTree

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    # open3d returns the sampled cloud, not indices; recover them with an exact lookup.
    sampled = np.asarray(pcd.farthest_point_down_sample(n, start_index).points)
    _, idx = cKDTree(pts).query(sampled, k=1)
    return _pad(idx.astype(np.int64), n)


def resample_cloud(cloud: np.ndarray, n: int = 1024, start_index: int = 0) -> np.ndarray:
    """FPS a cloud to exactly `n` points (float32), the fixed size the network expects.

    The same points as `cloud[farthest_point_sample(cloud, n)]`, without the index lookup
    (this runs on every observation).
    """
    pts = check_cloud(cloud, "cloud")
    if n <= 0 or pts.shape[0] <= n or _fps_kernel() is not None:
        # With numba the indices are open3d's own (no lookup to skip); without, only the call
        # that finds numba missing takes this path.
        return pts[farthest_point_sample(pts, n, start_index)].astype(np.float32)
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    out = np.asarray(pcd.farthest_point_down_sample(n, start_index).points, dtype=np.float32)
    return out[_pad(np.arange(len(out)), n)]


def centroid_farthest_index(points: np.ndarray) -> int:
    """The FPS start that does not depend on the point order: the point farthest from the
    centroid (computed in the points' own dtype). Every network input and descriptor starts here."""
    return int(np.argmax(((points - points.mean(axis=0)) ** 2).sum(axis=1)))


def resample_order_free(
    cloud: object, n: int, *, min_points: int = 16, name: str = "cloud"
) -> np.ndarray:
    """A validated cloud FPS'd to exactly `n` points from `centroid_farthest_index`, as float32.

    The one input preparation of the networks and grasp selectors: the same cloud in any point
    order gives the same sample. A cloud of exactly `n` points is kept as it is; fewer than
    `min_points` (or NaNs) raise ValueError naming `name`.
    """
    pts = check_cloud(cloud, name, min_points=min_points)
    if pts.shape[0] != n:
        pts = resample_cloud(pts, n, start_index=centroid_farthest_index(pts))
    return np.ascontiguousarray(pts, dtype=np.float32)
