"""Several calibrated views of one object as one cloud.

Each view is already in the world frame (its camera's calibration applied), so fusing is a
validated concatenation; the fused cloud is then sampled like a single view's (farthest point
sampling spreads the samples over space, so the overlap's double density does not bias it).
The simulator's second camera (`SceneConfig.cameras` 2) and `robots.cameras.FusedCamera` both
fuse here, so one model serves one or two views.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from deformernet.geometry.validation import check_cloud


def fuse_clouds(clouds: Sequence[np.ndarray], names: Sequence[str] | None = None) -> np.ndarray:
    """(sum N_i, 3) float64: the views' points in one array, each checked (finite, N x 3);
    a view that sees nothing (0 points) contributes nothing."""
    if not len(clouds):
        raise ValueError("fuse_clouds: no views given")
    names = list(names) if names is not None else [f"view {i}" for i in range(len(clouds))]
    parts = []
    for cloud, name in zip(clouds, names, strict=True):
        arr = np.asarray(cloud, dtype=np.float64)
        if arr.size == 0:
            continue
        parts.append(check_cloud(arr, name, min_points=1).astype(np.float64, copy=False))
    if not parts:
        return np.zeros((0, 3))
    return np.concatenate(parts, axis=0)
