"""Farthest point sampling through open3d (the original's Python loop was its bottleneck)."""

from __future__ import annotations

import numpy as np

from deformernet.geometry.validation import check_cloud

# open3d (with its web-viewer dependencies) and scipy take ~1.5 s to import: they load on first
# use, so that every command's --help (which imports this module through the configs) is fast.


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
    import open3d as o3d
    from scipy.spatial import cKDTree

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    # open3d returns the sampled cloud, not indices; recover them with an exact lookup.
    sampled = np.asarray(pcd.farthest_point_down_sample(n, start_index).points)
    _, idx = cKDTree(pts).query(sampled, k=1)
    return idx.astype(np.int64)


def resample_cloud(cloud: np.ndarray, n: int = 1024, start_index: int = 0) -> np.ndarray:
    """FPS a cloud to exactly `n` points (float32), the fixed size the network expects.

    The same points as `cloud[farthest_point_sample(cloud, n)]`, without the index lookup
    (this runs on every observation).
    """
    pts = check_cloud(cloud, "cloud")
    if n <= 0 or pts.shape[0] <= n:
        return pts[farthest_point_sample(pts, n, start_index)].astype(np.float32)
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return np.asarray(pcd.farthest_point_down_sample(n, start_index).points, dtype=np.float32)
