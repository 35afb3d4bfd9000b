"""Input checks with messages that name the offending value, used by every public entry point."""

from __future__ import annotations

import numpy as np

__all__ = [
    "as_points",
    "check_camera_translation",
    "check_cloud",
    "check_object_cloud",
    "check_table_cloud",
    "check_vector",
]


def as_points(cloud: object, name: str = "cloud") -> np.ndarray:
    """`cloud` as a float64 (N, 3) array, NaN and infinity left in (a camera's raw cloud has
    them), or a ValueError naming `name` when it is not numbers of that shape."""
    try:
        arr = np.asarray(cloud, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot be read as an array of numbers ({exc})") from exc
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of points, got shape {arr.shape}")
    return arr


def check_cloud(cloud: object, name: str = "cloud", min_points: int = 1) -> np.ndarray:
    """Return `cloud` as a float64 (N, 3) array, or raise ValueError saying what is wrong."""
    arr = as_points(cloud, name)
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


UNITS_HINT = "values must be in metres (millimetres? divide by 1000)"
"""The hint every check adds when a length looks like millimetres."""


def _distinct_points(arr: np.ndarray, name: str, min_distinct: int) -> np.ndarray:
    """The distinct points of `arr`, at least `min_distinct` of them."""
    distinct = np.unique(arr, axis=0)
    if distinct.shape[0] < min_distinct:
        raise ValueError(
            f"{name}: has {distinct.shape[0]} distinct points ({arr.shape[0]} in all), at least "
            f"{min_distinct} are needed"
        )
    return distinct


def _extent(arr: np.ndarray) -> float:
    return float((arr.max(axis=0) - arr.min(axis=0)).max())


def check_object_cloud(cloud: object, name: str = "cloud", min_distinct: int = 64) -> np.ndarray:
    """`check_cloud` plus what the model needs of an object cloud: at least `min_distinct`
    distinct points and an extent (largest bounding-box side) between 5 mm and 2 m."""
    arr = check_cloud(cloud, name, min_points=1)
    _distinct_points(arr, name, min_distinct)
    extent = _extent(arr)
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


MIN_TABLE_POINTS = 50
"""Fewest distinct points a table cloud needs for a plane fit worth trusting."""
MAX_SCENE_M = 20.0
"""Largest plausible scene extent or camera distance (metres): beyond it, millimetres."""


def check_table_cloud(cloud: object, name: str = "table cloud") -> np.ndarray:
    """A cloud a plane can be fitted to: finite, at least `MIN_TABLE_POINTS` distinct points
    spanning two directions (not a line), and a scene's extent in metres."""
    arr = check_cloud(cloud, name, min_points=1)
    distinct = _distinct_points(arr, name, MIN_TABLE_POINTS)
    extent = _extent(arr)
    if extent > MAX_SCENE_M:
        raise ValueError(f"{name}: spans {extent:.4g} m, more than {MAX_SCENE_M:g} m; {UNITS_HINT}")
    centred = distinct - distinct.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] <= 1e-6 * max(sv[0], 1e-12):
        raise ValueError(
            f"{name}: its points lie on a line; a plane needs points spread over the table"
        )
    return arr


def check_camera_translation(translation: object, name: str) -> np.ndarray:
    """A camera's position (metres) within `MAX_SCENE_M` of the origin, else a units hint."""
    t = check_vector(translation, name)
    dist = float(np.linalg.norm(t))
    if dist > MAX_SCENE_M:
        raise ValueError(
            f"{name}: the camera is {dist:.4g} m from the origin, more than {MAX_SCENE_M:g} m; "
            f"{UNITS_HINT}"
        )
    return t
