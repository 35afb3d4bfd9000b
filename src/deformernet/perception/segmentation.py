"""Object segmentation for raw sensor clouds: the real-camera counterpart of the simulator's
segmentation mask.

A depth sensor sees the table, the clamp or plate that fixes the object, the instrument and
stray returns as well as the object. DeformerNet was trained on object-only clouds, so a real
scene goes through these steps, each configurable and each reported (how many points it removed):

1. `invalid`: NaN / infinite points (sensors mark missing returns that way);
2. `crop`: an optional axis-aligned box (in the cloud's frame) around the workspace;
3. `table`, `below_table`, `above_band`: the dominant plane is found with RANSAC (open3d
   `segment_plane`) and only points in a height band above it are kept (the original dropped
   points within 5 mm of the table);
4. `dark`: with colours, points darker than a threshold (black clamps, the grey instrument);
5. `outliers`: open3d statistical outlier removal (flying pixels, speckle);
6. `clusters`: DBSCAN (open3d), keep the largest cluster (the object).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np

from deformernet.config import COORDINATE, FRACTION, POSITIVE, SEED, Range, unbounded
from deformernet.geometry.validation import as_points, check_vector


@dataclass
class SegmentationConfig:
    """Every step of `segment_object`; a step whose switch is off is reported as skipped."""

    crop_min: Annotated[tuple[float, float, float] | None, COORDINATE] = None
    """Lower corner of a workspace box in the cloud's frame (m); None = no crop."""
    crop_max: Annotated[tuple[float, float, float] | None, COORDINATE] = None
    plane: bool = True
    """Find the table with RANSAC and keep the height band above it."""
    plane_distance: Annotated[float, Range(gt=0, le=1)] = 0.003
    """RANSAC inlier distance (m): sensor noise on the table."""
    plane_iterations: Annotated[int, Range(ge=1, le=10_000_000)] = 500
    min_height: Annotated[float, Range(ge=0, le=10)] = 0.005
    """Points lower than this above the table are dropped (the original's 5 mm)."""
    max_height: Annotated[float, Range(gt=0, le=10)] = 0.30
    """Points higher than this above the table are dropped (the arm, the room)."""
    up: Annotated[
        tuple[float, float, float] | None, unbounded("a direction (normalised where used)")
    ] = None
    """Direction that points away from the table into the object's side; None: use `viewpoint`."""
    viewpoint: Annotated[tuple[float, float, float], COORDINATE] = (0.0, 0.0, 0.0)
    """The sensor's position in the cloud's frame (the origin for a camera-frame cloud); the
    table normal is turned towards it when `up` is None."""
    min_intensity: Annotated[float | None, FRACTION] = None
    """With colours: drop points whose luminance (0.299 R + 0.587 G + 0.114 B, in [0, 1]) is
    below this; e.g. 0.2 removes black clamps and a dark instrument. None = off."""
    min_saturation: Annotated[float | None, FRACTION] = None
    """With colours: drop grey points (HSV saturation (max - min) / max below this), e.g. a metal
    instrument shaft; unlike luminance it is not fooled by shadows on a coloured object."""
    outliers: bool = True
    outlier_neighbors: Annotated[int, Range(ge=0, le=10_000)] = 20
    outlier_std_ratio: Annotated[float, POSITIVE] = 2.0
    cluster: bool = True
    cluster_eps: Annotated[float, Range(gt=0, le=10)] = 0.008
    """DBSCAN neighbourhood (m); a few times the point spacing on the object."""
    cluster_min_points: Annotated[int, Range(ge=1, le=10_000_000)] = 10
    min_points: Annotated[int, Range(ge=1, le=10_000_000)] = 16
    """Fewer object points than this is an error, not an empty result."""
    seed: Annotated[int, SEED] = 0
    """Seed of open3d's RANSAC hypotheses (a least-squares refit then makes the plane exact)."""

    def validate(self) -> SegmentationConfig:
        for name in ("plane_distance", "cluster_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"segmentation.{name}: must be positive, got {getattr(self, name)}"
                )
        if not self.max_height > self.min_height:
            raise ValueError(
                f"segmentation: max_height {self.max_height} must exceed min_height "
                f"{self.min_height}"
            )
        if (self.crop_min is None) != (self.crop_max is None):
            raise ValueError("segmentation: give both crop_min and crop_max, or neither")
        if self.crop_min is not None and np.any(np.asarray(self.crop_min) >= self.crop_max):
            raise ValueError(
                f"segmentation: crop_min {self.crop_min} must be below crop_max {self.crop_max}"
            )
        if self.outlier_neighbors < 1 or self.cluster_min_points < 1 or self.min_points < 1:
            raise ValueError("segmentation: neighbour and point counts must be at least 1")
        return self


@dataclass
class SegmentationResult:
    """The object's points and what every step did, in order."""

    points: np.ndarray
    """(M, 3) object points, float64, in the input's frame."""
    colors: np.ndarray | None
    indices: np.ndarray
    """(M,) rows of the input cloud that were kept."""
    plane: np.ndarray | None
    """Table plane (a, b, c, d), unit normal pointing to the object's side: a x + b y + c z + d
    is the height above the table."""
    removed: dict[str, int] = field(default_factory=dict)
    """Points removed by each step, in the order they ran."""
    skipped: list[str] = field(default_factory=list)
    n_input: int = 0
    cluster_sizes: list[int] = field(default_factory=list)
    """Sizes of every DBSCAN cluster, largest first (the first is kept)."""

    def summary(self) -> dict[str, Any]:
        """JSON-ready report: counts per step, plane, cluster sizes."""
        return {
            "input_points": self.n_input,
            "object_points": int(self.points.shape[0]),
            "removed": dict(self.removed),
            "skipped": list(self.skipped),
            "plane": None if self.plane is None else [float(v) for v in self.plane],
            "cluster_sizes": list(self.cluster_sizes[:10]),
        }


def _luminance(colors: np.ndarray) -> np.ndarray:
    return colors @ np.array([0.299, 0.587, 0.114])


def _saturation(colors: np.ndarray) -> np.ndarray:
    hi = colors.max(axis=1)
    return np.divide(hi - colors.min(axis=1), hi, out=np.zeros_like(hi), where=hi > 1e-9)


def _check_colors(colors: object, n: int) -> np.ndarray:
    try:
        c = np.asarray(colors, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"colors: cannot be read as numbers ({exc})") from exc
    if c.shape != (n, 3):
        raise ValueError(f"colors: expected ({n}, 3) to match the cloud, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("colors: contain NaN or infinity")
    if c.max(initial=0.0) > 1.0:
        if c.max() > 255.0:
            raise ValueError(f"colors: must be in [0, 1] or [0, 255], max is {c.max():g}")
        c = c / 255.0
    return c


def fit_table_plane(
    points: np.ndarray, config: SegmentationConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC plane (a, b, c, d) with the normal towards the object side, and its inlier indices."""
    import open3d as o3d

    cfg = config or SegmentationConfig()
    if points.shape[0] < 3:
        raise ValueError(f"table plane: needs at least 3 points, got {points.shape[0]}")
    o3d.utility.random.seed(int(cfg.seed))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    model, _ = pcd.segment_plane(cfg.plane_distance, 3, int(cfg.plane_iterations))
    plane = np.asarray(model, dtype=np.float64).reshape(4)
    plane /= np.linalg.norm(plane[:3])
    # open3d's RANSAC is multi-threaded and differs slightly from run to run even when seeded;
    # a least-squares refit on the inliers, repeated until the inlier set is stable, makes the
    # result reproducible (and more accurate than the 3-point hypothesis).
    inliers = np.flatnonzero(np.abs(points @ plane[:3] + plane[3]) <= cfg.plane_distance)
    for _ in range(10):
        sel = points[inliers]
        centre = sel.mean(axis=0)
        normal = np.linalg.svd(sel - centre, full_matrices=False)[2][-1]
        normal *= np.sign(normal @ plane[:3]) or 1.0
        plane = np.append(normal, -normal @ centre)
        new = np.flatnonzero(np.abs(points @ plane[:3] + plane[3]) <= cfg.plane_distance)
        if new.size < 3:
            break
        if np.array_equal(new, inliers):
            break
        inliers = new
    if cfg.up is not None:
        sign = np.sign(plane[:3] @ check_vector(cfg.up, "segmentation.up"))
    else:
        view = check_vector(cfg.viewpoint, "segmentation.viewpoint")
        h_view = plane[:3] @ view + plane[3]
        if abs(h_view) > cfg.plane_distance:
            sign = np.sign(h_view)
        else:  # the viewpoint lies on the plane: the side that holds more of the rest
            h = points @ plane[:3] + plane[3]
            off = np.abs(h) > cfg.plane_distance
            sign = 1.0 if (h[off] > 0).sum() >= (h[off] < 0).sum() else -1.0
    if sign == 0:
        raise ValueError("segmentation.up: is parallel to the table plane")
    return plane * sign, inliers.astype(np.int64)


def segment_object(
    cloud: np.ndarray,
    colors: np.ndarray | None = None,
    config: SegmentationConfig | None = None,
) -> SegmentationResult:
    """The object's points in a raw scene cloud (table, fixtures, tool and outliers removed).

    Raises ValueError naming the step that left too few points, so a bad threshold is obvious.
    """
    import open3d as o3d

    cfg = (config or SegmentationConfig()).validate()
    pts = as_points(cloud, "cloud")
    n_input = pts.shape[0]
    cols = None if colors is None else _check_colors(colors, n_input)
    idx = np.arange(n_input)
    removed: dict[str, int] = {}
    skipped: list[str] = []

    def keep(name: str, mask: np.ndarray, counted: bool = False) -> None:
        nonlocal idx
        if not counted:
            removed[name] = int((~mask).sum())
        idx = idx[mask]
        if idx.size < cfg.min_points:
            steps = ", ".join(f"{k} -{v}" for k, v in removed.items())
            raise ValueError(
                f"segmentation: only {idx.size} of {n_input} points left after '{name}' "
                f"(at least {cfg.min_points} needed; removed so far: {steps}); check its settings"
            )

    keep("invalid", np.isfinite(pts).all(axis=1))
    if cfg.crop_min is not None:
        p = pts[idx]
        keep("crop", np.all((p >= cfg.crop_min) & (p <= cfg.crop_max), axis=1))
    else:
        skipped.append("crop")
    plane = None
    if cfg.plane:
        plane, _ = fit_table_plane(pts[idx], cfg)
        h = pts[idx] @ plane[:3] + plane[3]
        below = h < -cfg.plane_distance
        table = (~below) & (h < cfg.min_height)
        above = h > cfg.max_height
        removed["table"] = int(table.sum())
        removed["below_table"] = int(below.sum())
        removed["above_band"] = int(above.sum())
        keep("table plane and height band", ~(table | below | above), counted=True)
    else:
        skipped.append("plane")
    if cfg.min_intensity is not None and cols is not None:
        keep("dark", _luminance(cols[idx]) >= cfg.min_intensity)
    else:
        skipped.append("dark" if cols is not None else "dark (no colors)")
    if cfg.min_saturation is not None and cols is not None:
        keep("grey", _saturation(cols[idx]) >= cfg.min_saturation)
    else:
        skipped.append("grey" if cols is not None else "grey (no colors)")
    if cfg.outliers:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[idx]))
        _, ok = pcd.remove_statistical_outlier(cfg.outlier_neighbors, cfg.outlier_std_ratio)
        mask = np.zeros(idx.size, dtype=bool)
        mask[np.asarray(ok, dtype=np.int64)] = True
        keep("outliers", mask)
    else:
        skipped.append("outliers")
    sizes: list[int] = []
    if cfg.cluster:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[idx]))
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            labels = np.asarray(pcd.cluster_dbscan(cfg.cluster_eps, cfg.cluster_min_points))
        counts = np.bincount(labels[labels >= 0]) if (labels >= 0).any() else np.zeros(0, int)
        sizes = sorted((int(c) for c in counts if c > 0), reverse=True)
        if not sizes:
            raise ValueError(
                f"segmentation: DBSCAN found no cluster in {idx.size} points (eps "
                f"{cfg.cluster_eps} m, min_points {cfg.cluster_min_points}); raise cluster_eps"
            )
        keep("clusters", labels == int(np.argmax(counts)))
    else:
        skipped.append("clusters")
    return SegmentationResult(
        points=pts[idx],
        colors=None if cols is None else cols[idx],
        indices=idx,
        plane=plane,
        removed=removed,
        skipped=skipped,
        n_input=n_input,
        cluster_sizes=sizes,
    )
