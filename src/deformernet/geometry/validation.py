"""Input checks with messages that name the offending value, used by every public entry point."""

from __future__ import annotations

import numpy as np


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
