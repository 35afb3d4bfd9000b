"""Input checks with messages that name the offending value, used by every public entry point."""

from __future__ import annotations

import numpy as np

from deformernet.config import check_output_dir, check_output_file

__all__ = [
    "check_cloud",
    "check_object_cloud",
    "check_output_dir",
    "check_output_file",
    "check_vector",
]


def check_cloud(cloud: object, name: str = "cloud", min_points: int = 1) -> np.ndarray:
    """Return `cloud` as a float64 (N, 3) array, or raise ValueError saying what is wrong."""
    try:
        arr = np.asarray(cloud, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot be read as an array of numbers ({exc})") from exc
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of points, got shape {arr.shape}")
    if arr.shape[0] < min_points:
        raise ValueError(f"{name}: has {arr.shape[0]} points, at least {min_points} are needed")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ValueError(
            f"{name}: {int(bad.sum())} of {arr.shape[0]} points are NaN or infinite "
            f"(first at row {int(np.argmax(bad))})"
        )
    return arr


def check_vector(value: object, name: str, size: int = 3) -> np.ndarray:
    """Return a finite float64 vector of length `size`, or raise ValueError naming it."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot be read as {size} numbers ({exc})") from exc
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected {size} numbers, got {arr.size}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or infinity: {arr.tolist()}")
    return arr


MIN_EXTENT_M = 0.005
"""Smallest plausible object extent (metres): below it the cloud is a speck, or not in metres."""
MAX_EXTENT_M = 2.0
"""Largest plausible object extent (metres): above it the cloud is a room, or in millimetres."""


def check_object_cloud(cloud: object, name: str = "cloud", min_distinct: int = 64) -> np.ndarray:
    """`check_cloud` plus what the model needs of an object cloud: at least `min_distinct`
    distinct points and an extent (largest bounding-box side) between 5 mm and 2 m."""
    arr = check_cloud(cloud, name, min_points=1)
    distinct = int(np.unique(arr, axis=0).shape[0])
    if distinct < min_distinct:
        raise ValueError(
            f"{name}: has {distinct} distinct points ({arr.shape[0]} in all), at least "
            f"{min_distinct} are needed"
        )
    extent = float((arr.max(axis=0) - arr.min(axis=0)).max())
    if extent > MAX_EXTENT_M:
        raise ValueError(
            f"{name}: spans {extent:.4g} m, more than an object's {MAX_EXTENT_M:g} m; points must "
            f"be in metres (a cloud in millimetres? divide by 1000), or segment the scene first"
        )
    if extent < MIN_EXTENT_M:
        raise ValueError(
            f"{name}: spans only {extent * 1000:.3g} mm, less than {MIN_EXTENT_M * 1000:g} mm; "
            "points must be in metres (a cloud in kilometres, or a single blob?)"
        )
    return arr
