"""Camera-to-robot calibration: a rigid transform from tool-tip point pairs, the table plane, and
the JSON file that holds both (`deformernet calibrate` writes it, `servo --calibration` reads it).

Frames: the robot's base frame is the world frame of a real episode. A camera turns its depth
pixels into camera-frame points, then `camera_to_robot` (4x4) maps them into the robot frame,
where `measured_cp` reports the tool tip.

    deformernet calibrate --pairs pairs.json --table-cloud table.ply --out calibration.json
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np

from deformernet.config import OUT_FILE, Range, atomic_write_text
from deformernet.geometry.validation import UNITS_HINT, check_camera_translation

CALIBRATION_VERSION = 1
MAX_RESIDUAL_MM = 1000.0
"""A fit whose worst pair misses by more than a metre was made in other units than metres."""


def check_transform(value: object, name: str = "transform") -> np.ndarray:
    """A 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1), as float64."""
    t = np.asarray(value, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {t.shape}")
    if not np.isfinite(t).all():
        raise ValueError(f"{name}: has non-finite entries")
    if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{name}: last row must be 0 0 0 1, got {t[3].tolist()}")
    r = t[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
        raise ValueError(f"{name}: the 3x3 block is not a rotation (orthonormal, det +1)")
    return t


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    p = np.asarray(points, dtype=np.float64)
    return p @ transform[:3, :3].T + transform[:3, 3]


def rigid_transform(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform T with target ~ T(source) (Kabsch/Umeyama without scale).

    Returns the 4x4 transform and the per-pair residual distances (m).
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(
            f"point pairs: need two (N, 3) arrays of the same shape, got {src.shape}, {dst.shape}"
        )
    if src.shape[0] < 3:
        raise ValueError(f"point pairs: need at least 3 pairs, got {src.shape[0]}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ValueError("point pairs: contain non-finite coordinates")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    if np.linalg.matrix_rank(a, tol=1e-6) < 2:
        raise ValueError(
            "point pairs: the camera points are (nearly) collinear; move the tool to poses that "
            "span a plane or a volume"
        )
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, mu_d - r @ mu_s
    residuals = np.linalg.norm(transform_points(t, src) - dst, axis=1)
    return t, residuals


def table_plane(points: np.ndarray, distance: float = 0.003, iterations: int = 500) -> np.ndarray:
    """The dominant plane (a, b, c, d) of a cloud, unit normal towards the cloud's origin side.

    Uses the segmentation's RANSAC + refit (`perception.segmentation.fit_table_plane`).
    """
    from deformernet.geometry.validation import check_table_cloud
    from deformernet.perception.segmentation import SegmentationConfig, fit_table_plane

    pts = check_table_cloud(points, "table cloud")
    plane, inliers = fit_table_plane(
        pts, SegmentationConfig(plane_distance=distance, plane_iterations=iterations)
    )
    if inliers.size < 0.2 * pts.shape[0]:
        raise ValueError(
            f"table cloud: only {inliers.size} of {pts.shape[0]} points lie on the best plane; "
            "is the table in view?"
        )
    return plane


def transform_plane(transform: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """A plane (a, b, c, d) given in frame A, expressed in frame B, for T mapping A to B."""
    n, d = np.asarray(plane[:3], dtype=np.float64), float(plane[3])
    r, t = transform[:3, :3], transform[:3, 3]
    n2 = r @ n
    return np.append(n2, d - n2 @ t)


@dataclass
class Calibration:
    """What `servo --calibration` needs: the camera extrinsic and (optionally) the table."""

    camera_to_robot: np.ndarray = field(default_factory=lambda: np.eye(4))
    """4x4: camera-frame points (OpenCV: x right, y down, z forward, metres) -> robot base."""
    table_plane: np.ndarray | None = None
    """(a, b, c, d) in the robot frame, unit normal towards the camera's side (up):
    a x + b y + c z + d is the height above the table (m)."""
    residual_mm: dict[str, float] | None = None
    """Pair residuals of the fit (mean, max, rms; millimetres)."""
    pairs: int = 0
    notes: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.camera_to_robot = check_transform(self.camera_to_robot, "camera_to_robot")
        if self.table_plane is not None:
            p = np.asarray(self.table_plane, dtype=np.float64).reshape(-1)
            if p.shape != (4,) or not np.isfinite(p).all() or np.linalg.norm(p[:3]) < 1e-9:
                raise ValueError(f"table_plane: expected 4 finite numbers, got {p.tolist()}")
            self.table_plane = p / np.linalg.norm(p[:3])

    def check_units(self, source: str) -> Calibration:
        """Refuse a camera farther than a scene from the robot: a fit made in millimetres."""
        try:
            check_camera_translation(self.camera_to_robot[:3, 3], "camera_to_robot translation")
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None
        return self

    @property
    def camera_position(self) -> np.ndarray:
        """The camera's optical centre in the robot frame."""
        return self.camera_to_robot[:3, 3].copy()

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": CALIBRATION_VERSION,
            "camera_to_robot": self.camera_to_robot.tolist(),
            "table_plane": None if self.table_plane is None else self.table_plane.tolist(),
            "residual_mm": self.residual_mm,
            "pairs": self.pairs,
            "notes": self.notes,
        }

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        atomic_write_text(p, json.dumps(self.to_dict(), indent=2) + "\n")
        return p

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a calibration file; every error names the file."""
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"calibration {p}: no such file")
        try:
            raw = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"calibration {p}: not JSON ({exc})") from exc
        if not isinstance(raw, dict) or "camera_to_robot" not in raw:
            raise ValueError(f"calibration {p}: no 'camera_to_robot' matrix")
        if raw.get("version", CALIBRATION_VERSION) != CALIBRATION_VERSION:
            raise ValueError(f"calibration {p}: version {raw.get('version')} is not supported")
        worst = (raw.get("residual_mm") or {}).get("max")
        if isinstance(worst, int | float) and not (0 <= worst <= MAX_RESIDUAL_MM):
            raise ValueError(
                f"calibration {p}: its largest pair residual is {worst:.4g} mm, more than "
                f"{MAX_RESIDUAL_MM:g} mm: the fit was made in other units; {UNITS_HINT}"
            )
        try:
            cal = cls(
                camera_to_robot=np.asarray(raw["camera_to_robot"], dtype=np.float64),
                table_plane=raw.get("table_plane"),
                residual_mm=raw.get("residual_mm"),
                pairs=int(raw.get("pairs", 0)),
                notes=dict(raw.get("notes") or {}),
            )
        except (ValueError, TypeError) as exc:
            raise ValueError(f"calibration {p}: {exc}") from exc
        return cal.check_units(f"calibration {p}")


def residual_summary(residuals: np.ndarray) -> dict[str, float]:
    r = np.asarray(residuals, dtype=np.float64) * 1000.0
    return {
        "mean": float(r.mean()),
        "max": float(r.max()),
        "rms": float(np.sqrt(np.mean(r**2))),
    }


def calibrate_from_pairs(
    camera_points: np.ndarray,
    robot_points: np.ndarray,
    table_cloud_camera: np.ndarray | None = None,
) -> Calibration:
    """Fit camera_to_robot from tool-tip pairs; the table plane from a camera-frame cloud."""
    t, res = rigid_transform(camera_points, robot_points)
    plane = None
    if table_cloud_camera is not None:
        # the normal points to the camera's side of the table, i.e. up, in the robot frame too
        plane = transform_plane(t, table_plane(table_cloud_camera))
    return Calibration(t, plane, residual_summary(res), int(len(res)))


def read_pairs(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Tool-tip pairs from JSON (`[{"camera": [x,y,z], "robot": [x,y,z]}, ...]` or
    `{"camera": [[...]], "robot": [[...]]}`) or CSV (`cx,cy,cz,rx,ry,rz` per line, metres)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"pairs {p}: no such file")
    try:
        if p.suffix.lower() == ".json":
            raw = json.loads(p.read_text())
            if isinstance(raw, dict):
                cam, rob = raw["camera"], raw["robot"]
            else:
                cam = [r["camera"] for r in raw]
                rob = [r["robot"] for r in raw]
            cam = np.asarray(cam, dtype=np.float64)
            rob = np.asarray(rob, dtype=np.float64)
        elif p.suffix.lower() == ".csv":
            rows = np.loadtxt(p, delimiter=",", comments="#", ndmin=2)
            if rows.shape[1] != 6:
                raise ValueError(f"expected 6 columns (cx cy cz rx ry rz), got {rows.shape[1]}")
            cam, rob = rows[:, :3], rows[:, 3:]
        else:
            raise ValueError("use .json or .csv")
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
        raise ValueError(f"pairs {p}: {type(exc).__name__}: {exc}") from exc
    if cam.ndim != 2 or cam.shape[-1] != 3 or cam.shape != rob.shape:
        raise ValueError(f"pairs {p}: camera {cam.shape} and robot {rob.shape} must be (N, 3)")
    return cam, rob


@dataclass
class CalibrateConfig:
    """Fit the camera-to-robot transform from tool-tip pairs and the table plane; write JSON."""

    pairs: Path
    """Tool-tip observations: JSON or CSV of (camera xyz, robot xyz) pairs in metres, at least 3
    non-collinear poses (6 or more spread over the workspace is better)."""
    table_cloud: Path | None = None
    """A raw camera-frame cloud of the table (any `read_cloud` format) for the table plane."""
    out: Annotated[Path, OUT_FILE] = Path("calibration.json")
    max_residual_mm: Annotated[float, Range(gt=0, le=1000)] = 5.0
    """Fail when the largest pair residual exceeds this (a wrong pair, or units not metres)."""


def run_calibrate(cfg: CalibrateConfig) -> Calibration:
    from deformernet.geometry.io import read_cloud

    cam, rob = read_pairs(cfg.pairs)
    table = None
    if cfg.table_cloud is not None:
        table = read_cloud(cfg.table_cloud).points
    cal = calibrate_from_pairs(cam, rob, table)
    cal.notes = {"pairs_file": str(cfg.pairs), "table_cloud": str(cfg.table_cloud or "")}
    if cal.residual_mm["max"] > cfg.max_residual_mm:
        raise ValueError(
            f"pairs {cfg.pairs}: largest residual {cal.residual_mm['max']:.1f} mm exceeds "
            f"--max-residual-mm {cfg.max_residual_mm} (a wrong pair, or not metres?)"
        )
    cal.check_units(f"pairs {cfg.pairs}")
    cal.save(cfg.out)
    return cal


__all__ = [
    "CalibrateConfig",
    "Calibration",
    "calibrate_from_pairs",
    "check_transform",
    "read_pairs",
    "rigid_transform",
    "table_plane",
    "transform_plane",
    "transform_points",
]
