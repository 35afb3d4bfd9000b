"""Grasp-point pieces shared by the selectors (`control.manipulation_point`) and by the
trainers' validation (`training.keypoints`): candidates, snapping, the keypoint heuristic.

They live here, below both control/ and training/, so that training never imports control.
Plain numpy apart from `keypoint_choice`, which runs a `KeypointNet` on two organized images.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from deformernet.geometry import check_cloud
from deformernet.models.keypoints import KeypointNet


def check_candidates(candidates: object) -> np.ndarray:
    """(C, 3) finite candidates, at least one; else a ValueError that says so."""
    return check_cloud(candidates, "candidates (graspable points)", min_points=1)


def snap_to_candidates(point: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, int]:
    """The nearest candidate (a copy) and its row."""
    c = check_candidates(candidates)
    p = np.asarray(point, dtype=np.float64).reshape(3)
    if not np.isfinite(p).all():
        raise ValueError(f"manipulation point: not finite {p.tolist()}")
    i = int(np.argmin(((c - p) ** 2).sum(axis=1)))
    return c[i].copy(), i


def default_top_m(num_keypoints: int) -> int:
    """M = 5 % of the keypoints, at least 3 (K = 200 -> 10), never more than K."""
    return int(min(num_keypoints, max(3, round(0.05 * num_keypoints))))


def keypoint_heuristic(
    initial_keypoints: np.ndarray, goal_keypoints: np.ndarray, top_m: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point, chosen keypoint indices, displacements (K, 3)) of matched 3D keypoints.

    The point is the mean initial position of the `top_m` keypoints that moved most, weighted
    by how far each moved (a plain mean when none moved).
    """
    a = check_cloud(initial_keypoints, "initial keypoints")
    b = check_cloud(goal_keypoints, "goal keypoints")
    if a.shape != b.shape:
        raise ValueError(f"keypoints: initial {a.shape} and goal {b.shape} must match row by row")
    if not 1 <= top_m <= len(a):
        raise ValueError(f"top_m: must be in 1..{len(a)} (the keypoints), got {top_m}")
    disp = b - a
    mag = np.linalg.norm(disp, axis=1)
    chosen = np.argsort(-mag, kind="stable")[:top_m]
    w = mag[chosen]
    if w.sum() <= 1e-12:
        point = a[chosen].mean(axis=0)
    else:
        point = (w[:, None] * a[chosen]).sum(axis=0) / w.sum()
    return point, chosen, disp


@dataclass
class KeypointChoice:
    """What the keypoint heuristic saw and chose on one (initial, goal) pair of views."""

    point: np.ndarray
    """The heuristic's point (3,), not snapped to the candidates."""
    chosen: np.ndarray
    displacement: np.ndarray
    """(K, 3) goal minus initial position of every keypoint."""
    initial_keypoints: np.ndarray
    goal_keypoints: np.ndarray
    initial_uv: np.ndarray
    goal_uv: np.ndarray


def keypoint_choice(
    model: KeypointNet, initial_organized: np.ndarray, goal_organized: np.ndarray, top_m: int
) -> KeypointChoice:
    """Detect keypoints on both (checked) organized images and apply `keypoint_heuristic`."""
    uv_a, kp_a = model.detect(initial_organized)
    uv_b, kp_b = model.detect(goal_organized)
    point, chosen, disp = keypoint_heuristic(kp_a, kp_b, top_m)
    return KeypointChoice(point, chosen, disp, kp_a, kp_b, uv_a, uv_b)


_HALF_SPACE = re.compile(r"^\s*([xyz])\s*([<>])=?\s*([-+]?[0-9.]+(?:e[-+]?\d+)?)\s*$", re.I)
_END_SLAB = re.compile(r"^\s*([xyz])\s*(min|max)\s*:\s*([0-9.]+)\s*%\s*$", re.I)


def fixed_side_mask(cloud: np.ndarray, spec: str) -> np.ndarray:
    """Rows of `cloud` inside the fixed-side region `spec` (True = fixed, not graspable).

    Region forms, comma-separated for a union:
    `y<-0.05` / `x>0.1` (a half-space, metres, the cloud's frame) and
    `ymin:25%` / `xmax:10%` (that share of the cloud's extent at the low / high end of an axis).
    """
    pts = check_cloud(cloud, "cloud")
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError("fixed side: empty specification")
    fixed = np.zeros(len(pts), dtype=bool)
    for part in spec.split(","):
        axis_of = {"x": 0, "y": 1, "z": 2}
        m = _HALF_SPACE.match(part)
        if m:
            ax, op, val = axis_of[m.group(1).lower()], m.group(2), float(m.group(3))
            fixed |= pts[:, ax] < val if op == "<" else pts[:, ax] > val
            continue
        m = _END_SLAB.match(part)
        if m:
            ax, end, pct = axis_of[m.group(1).lower()], m.group(2).lower(), float(m.group(3))
            if not 0 <= pct <= 100:
                raise ValueError(f"fixed side {part!r}: the share must be 0-100 %")
            lo, hi = pts[:, ax].min(), pts[:, ax].max()
            cut = (hi - lo) * pct / 100
            fixed |= pts[:, ax] < lo + cut if end == "min" else pts[:, ax] > hi - cut
            continue
        raise ValueError(
            f"fixed side {part!r}: expected e.g. 'y<-0.05', 'x>0.1' (metres) or 'ymin:25%' "
            "(that share of the extent at the low end of y)"
        )
    return fixed


def candidates_from_cloud(cloud: np.ndarray, fixed_side: str | None) -> np.ndarray:
    """Graspable points of a real initial cloud: every point outside the fixed-side region."""
    pts = check_cloud(cloud, "initial cloud", min_points=1)
    if fixed_side is None:
        return pts.copy()
    keep = ~fixed_side_mask(pts, fixed_side)
    if not keep.any():
        raise ValueError(f"fixed side {fixed_side!r}: covers the whole initial cloud")
    return pts[keep]


__all__ = [
    "KeypointChoice",
    "candidates_from_cloud",
    "check_candidates",
    "default_top_m",
    "fixed_side_mask",
    "keypoint_choice",
    "keypoint_heuristic",
    "snap_to_candidates",
]
