"""Where to grasp: choose the manipulation point from the initial and the goal cloud only.

Five methods, one interface (`select(MPInputs) -> MPSelection`):

* `KeypointSelector` (the paper's heuristic): detect K Transporter keypoints in the initial and
  the goal organized clouds, match keypoint j to keypoint j, take the M with the largest 3D
  displacement and return their displacement-weighted mean initial position;
* `RegressionSelector`: a DeformerNet-style network (shared PointConv encoder on both clouds,
  head on the feature difference, 3 outputs) regressing the point directly, the original's
  `DeformerNetManiPoint` idea; it predicts the offset from the initial cloud's centroid;
* `PredictorSelector`: the dense predictor of the later DeformerNet work (arXiv 2305.04449),
  `models.mp_predictor`: a score for every point of the initial cloud given the goal; the
  best-scoring graspable point wins;
* `RandomSelector`: a uniformly random candidate (the floor);
* `OracleSelector`: the point that generated the goal (simulation only; the ceiling).

Every method ends the same way: the point is snapped to the nearest *candidate*, a point the
caller says can be grasped. In simulation the candidates are the free, upward-facing surface
vertices (`world.vertex_positions()[world.graspable_vertices()]`); on real data they are the
initial cloud minus a fixed-side region the user names (`candidates_from_cloud`). So a selected
point is always on the object surface and never on the fixed side.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from deformernet.geometry import check_cloud, resample_cloud
from deformernet.models.config import PREDICTOR_ROLE, REGRESSOR_ROLE
from deformernet.models.keypoints import (
    KeypointNet,
    PinholeView,
    check_organized,
    organize_cloud,
)
from deformernet.models.zoo import shipped_checkpoint, shipped_generalist

METHODS = ("oracle", "keypoint", "regression", "predictor", "random")


@dataclass
class MPInputs:
    """What a selector may look at: the two clouds (+ organized images) and the candidates."""

    initial_cloud: np.ndarray
    """(N, 3) object cloud before the grasp (world frame, metres)."""
    goal_cloud: np.ndarray
    candidates: np.ndarray
    """(C, 3) graspable points; the answer is always one of them."""
    initial_organized: np.ndarray | None = None
    """H x W x 3 organized cloud of the initial view (zeros off the object), if available."""
    goal_organized: np.ndarray | None = None


@dataclass
class MPSelection:
    """A chosen manipulation point and how it was chosen (JSON-ready via `to_dict`)."""

    point: np.ndarray
    """The chosen candidate (3,)."""
    candidate_index: int
    raw_point: np.ndarray
    """The method's point before snapping to the candidates."""
    method: str
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "manipulation_point": [float(x) for x in self.point],
            "candidate_index": int(self.candidate_index),
            "raw_point": [float(x) for x in self.raw_point],
            "snap_distance_mm": float(np.linalg.norm(self.point - self.raw_point) * 1000),
            **self.details,
        }


class Selector(Protocol):
    method: str

    def select(self, inputs: MPInputs) -> MPSelection: ...


# -- shared pieces -----------------------------------------------------------------------------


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


def _organized(
    organized: np.ndarray | None, cloud: np.ndarray, view: PinholeView | None, size: int, name: str
) -> np.ndarray:
    if organized is not None:
        return check_organized(organized, f"{name} organized cloud")
    if view is None:
        raise ValueError(
            f"{name}: the keypoint method needs an organized cloud, or a camera view to build "
            "one from the points (the checkpoint records none)"
        )
    return check_organized(organize_cloud(cloud, view, size), f"{name} cloud seen by the camera")


# -- the selectors -------------------------------------------------------------------------------


class KeypointSelector:
    """The paper's heuristic on Transporter keypoints (see the module docstring)."""

    method = "keypoint"

    def __init__(
        self, model: KeypointNet, top_m: int | None = None, view: PinholeView | None = None
    ) -> None:
        self.model = model.eval()
        k = model.cfg.num_keypoints
        self.top_m = default_top_m(k) if top_m is None else int(top_m)
        if not 1 <= self.top_m <= k:
            raise ValueError(f"top_m: must be in 1..{k} (the model's keypoints), got {top_m}")
        self.view = view

    def select(self, inputs: MPInputs) -> MPSelection:
        cand = check_candidates(inputs.candidates)
        init_c = check_cloud(inputs.initial_cloud, "initial cloud", min_points=1)
        goal_c = check_cloud(inputs.goal_cloud, "goal cloud", min_points=1)
        size = self.model.cfg.image_size
        org_a = _organized(inputs.initial_organized, init_c, self.view, size, "initial")
        org_b = _organized(inputs.goal_organized, goal_c, self.view, size, "goal")
        uv_a, kp_a = self.model.detect(org_a)
        uv_b, kp_b = self.model.detect(org_b)
        raw, chosen, disp = keypoint_heuristic(kp_a, kp_b, self.top_m)
        point, idx = snap_to_candidates(raw, cand)
        details = {
            "num_keypoints": int(len(kp_a)),
            "top_m": self.top_m,
            "keypoints_initial": kp_a.tolist(),
            "keypoints_goal": kp_b.tolist(),
            "keypoints_initial_uv": uv_a.tolist(),
            "keypoints_goal_uv": uv_b.tolist(),
            "displacement_mm": (np.linalg.norm(disp, axis=1) * 1000).tolist(),
            "selected_keypoints": chosen.tolist(),
        }
        return MPSelection(point, idx, raw, self.method, details)


def _start_index(points: np.ndarray) -> int:
    """Order-independent FPS start: the point farthest from the centroid (as models.policy)."""
    return int(np.argmax(((points - points.mean(axis=0)) ** 2).sum(axis=1)))


def prepare_cloud(cloud: object, num_points: int, name: str) -> np.ndarray:
    """Validated, FPS-resampled float32 (num_points, 3) cloud."""
    pts = check_cloud(cloud, name, min_points=16)
    if len(pts) != num_points:
        pts = resample_cloud(pts, num_points, start_index=_start_index(pts))
    return np.ascontiguousarray(pts, dtype=np.float32)


class RegressionSelector:
    """DeformerNet encoder + 3-output head: (initial, goal) -> point - centroid(initial)."""

    method = "regression"

    def __init__(self, model: torch.nn.Module, label_scale: float = 1000.0) -> None:
        self.model = model.eval()
        self.label_scale = float(label_scale)
        self.num_points = int(model.cfg.encoder.num_points)

    @torch.no_grad()
    def predict(self, initial_cloud: np.ndarray, goal_cloud: np.ndarray) -> np.ndarray:
        """The regressed point (3,) in metres, not snapped."""
        a = prepare_cloud(initial_cloud, self.num_points, "initial cloud")
        b = prepare_cloud(goal_cloud, self.num_points, "goal cloud")
        dev = next(self.model.parameters()).device
        out = self.model(
            torch.from_numpy(a).unsqueeze(0).to(dev), torch.from_numpy(b).unsqueeze(0).to(dev)
        )[0]
        offset = out.double().cpu().numpy() / self.label_scale
        if not np.isfinite(offset).all():
            raise FloatingPointError(f"regressor output is not finite: {offset.tolist()}")
        return a.astype(np.float64).mean(axis=0) + offset

    def select(self, inputs: MPInputs) -> MPSelection:
        cand = check_candidates(inputs.candidates)
        raw = self.predict(inputs.initial_cloud, inputs.goal_cloud)
        point, idx = snap_to_candidates(raw, cand)
        return MPSelection(point, idx, raw, self.method)


class PredictorSelector:
    """Dense predictor: a logit per point of the (resampled) initial cloud, given the goal.

    Candidate rule: every candidate belongs to its nearest scored point, and only scored points
    that some candidate belongs to may win (the others, e.g. on the fixed side, are masked). The
    answer is the winning point's nearest candidate among those that belong to it, so it is
    always a candidate, exactly as for the other methods.
    """

    method = "predictor"

    def __init__(self, model: torch.nn.Module) -> None:
        self.model = model.eval()
        self.num_points = int(model.cfg.encoder.num_points)

    @torch.no_grad()
    def scores(
        self, initial_cloud: np.ndarray, goal_cloud: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(scored points (P, 3): the initial cloud FPS-resampled, float64; their logits (P,))."""
        a = prepare_cloud(initial_cloud, self.num_points, "initial cloud")
        b = prepare_cloud(goal_cloud, self.num_points, "goal cloud")
        dev = next(self.model.parameters()).device
        logits = self.model(
            torch.from_numpy(a).unsqueeze(0).to(dev), torch.from_numpy(b).unsqueeze(0).to(dev)
        )[0]
        out = logits.double().cpu().numpy()
        if not np.isfinite(out).all():
            raise FloatingPointError("predictor output is not finite")
        return a.astype(np.float64), out

    def select(self, inputs: MPInputs) -> MPSelection:
        from scipy.spatial import cKDTree

        cand = check_candidates(inputs.candidates)
        pts, logits = self.scores(inputs.initial_cloud, inputs.goal_cloud)
        owner = cKDTree(pts).query(cand)[1]  # each candidate's nearest scored point
        graspable = np.zeros(len(pts), dtype=bool)
        graspable[owner] = True
        best = int(np.argmax(np.where(graspable, logits, -np.inf)))
        mine = np.flatnonzero(owner == best)
        idx = int(mine[np.argmin(((cand[mine] - pts[best]) ** 2).sum(axis=1))])
        prob = np.exp(logits - logits.max())
        prob /= prob.sum()
        details = {
            "score": float(logits[best]),
            "probability": float(prob[best]),
            "scored_points": int(len(pts)),
            "graspable_points": int(graspable.sum()),
            "best_point_unmasked": pts[int(np.argmax(logits))].tolist(),
        }
        return MPSelection(cand[idx].copy(), idx, pts[best].copy(), self.method, details)


class RandomSelector:
    """A uniformly random candidate; seeded, so a run is reproducible."""

    method = "random"

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def select(self, inputs: MPInputs) -> MPSelection:
        cand = check_candidates(inputs.candidates)
        idx = int(self.rng.integers(len(cand)))
        return MPSelection(cand[idx].copy(), idx, cand[idx].copy(), self.method)


class OracleSelector:
    """The point that generated the goal (known in simulation only), snapped like the others."""

    method = "oracle"

    def __init__(self, point: np.ndarray | None = None) -> None:
        self.point = None if point is None else np.asarray(point, dtype=np.float64).reshape(3)

    def select(self, inputs: MPInputs) -> MPSelection:
        if self.point is None:
            raise RuntimeError("OracleSelector: the true manipulation point is not set")
        point, idx = snap_to_candidates(self.point, inputs.candidates)
        return MPSelection(point, idx, self.point.copy(), self.method)


# -- loading ---------------------------------------------------------------------------------------


def shipped_keypoint_checkpoint(shape: str, stiffness_kpa: int) -> Path | None:
    """The keypoint model shipped for an object type (assets/keypoints/<shape>_<k>kpa), if any."""
    return shipped_checkpoint(shape, stiffness_kpa, "keypoints")


def shipped_regressor_checkpoint(shape: str, stiffness_kpa: int) -> Path | None:
    """The regressor shipped for an object type (assets/mp_regressor/<shape>_<k>kpa), if any."""
    return shipped_checkpoint(shape, stiffness_kpa, "mp_regressor")


def shipped_predictor_checkpoint(shape: str, stiffness_kpa: int) -> Path | None:
    """The dense predictor shipped for an object type (assets/mp_predictor/<shape>_<k>kpa), else
    the generalist one (assets/mp_predictor/generalist), else None."""
    return shipped_checkpoint(shape, stiffness_kpa, "mp_predictor") or shipped_generalist(
        "mp_predictor"
    )


def load_keypoint_selector(
    path: str | os.PathLike[str], top_m: int | None = None, device: str = "cpu"
) -> KeypointSelector:
    """A KeypointSelector from a `train-keypoints` run or model folder (with its camera)."""
    from deformernet.training.keypoints import camera_view, load_keypoint_model

    model, config = load_keypoint_model(path, device)
    return KeypointSelector(model, top_m, camera_view(config))


def load_regression_selector(
    path: str | os.PathLike[str], device: str = "cpu"
) -> RegressionSelector:
    """A RegressionSelector from a `train-mp-regressor` run or model folder."""
    from deformernet.training.checkpoint import load_checkpoint, resolve_run_dir

    directory = resolve_run_dir(path)
    model, config = load_checkpoint(directory, device, role=REGRESSOR_ROLE)
    scale = float(config.get("labels", {}).get("scale_from_metres", 1000.0))
    return RegressionSelector(model, scale)


def load_predictor_selector(path: str | os.PathLike[str], device: str = "cpu") -> PredictorSelector:
    """A PredictorSelector from a `train-mp-predictor` run or checkpoint folder."""
    from deformernet.training.mp_predictor import load_mp_predictor

    model, _ = load_mp_predictor(path, device)
    return PredictorSelector(model)


ORACLE_NOTE = "oracle: the manipulation point that generated the goal"


def resolve_selector(
    method: str,
    shape: str,
    stiffness_kpa: int,
    keypoint_checkpoint: str | os.PathLike[str] | None = None,
    regressor_checkpoint: str | os.PathLike[str] | None = None,
    top_m: int | None = None,
    seed: int = 0,
    predictor_checkpoint: str | os.PathLike[str] | None = None,
) -> tuple[Selector | None, str, str]:
    """(selector or None for the oracle, the method used, a one-line note for results files).

    `method="auto"` never uses the oracle: a model given by the caller (dense predictor, then
    keypoint model, then regressor), else one shipped for the object type (predictor, keypoint
    model, regressor: box 5 kPa has a regressor, measured closer to the oracle there than the
    generalist), else the shipped generalist predictor, which covers every object; with none of
    them it is an error that says how to add one or to name the oracle.
    """
    if method not in ("auto", *METHODS):
        raise ValueError(f"mp_method: {method!r}; choose auto or one of {METHODS}")
    if method == "auto":
        given = [
            ("predictor", predictor_checkpoint),
            ("keypoint", keypoint_checkpoint),
            ("regression", regressor_checkpoint),
        ]
        shipped = [  # the object type's own models first, then the generalist predictor
            ("predictor", shipped_checkpoint(shape, stiffness_kpa, "mp_predictor")),
            ("keypoint", shipped_keypoint_checkpoint(shape, stiffness_kpa)),
            ("regression", shipped_regressor_checkpoint(shape, stiffness_kpa)),
            ("predictor", shipped_predictor_checkpoint(shape, stiffness_kpa)),
        ]
        found = next(((m, c) for m, c in given + shipped if c is not None), None)
        if found is None:
            raise FileNotFoundError(
                f"mp_method auto: no grasp model for {shape} {stiffness_kpa} kPa (no dense "
                "predictor, keypoint model or regressor given or shipped); pass --mp-predictor "
                "RUN, or name --mp-method oracle to grasp where the simulator made the goal"
            )
        method = found[0]
        if method == "predictor":
            predictor_checkpoint = found[1]
        elif method == "keypoint":
            keypoint_checkpoint = found[1]
        else:
            regressor_checkpoint = found[1]
    if method == "oracle":
        return None, "oracle", ORACLE_NOTE
    if method == "random":
        return RandomSelector(seed), "random", "random: a uniformly random graspable point"
    if method == "keypoint":
        kp = keypoint_checkpoint or shipped_keypoint_checkpoint(shape, stiffness_kpa)
        if kp is None:
            raise FileNotFoundError(
                f"mp_method keypoint: no keypoint model for {shape} {stiffness_kpa} kPa; train "
                "one with `deformernet train-keypoints` and pass --keypoint-checkpoint RUN"
            )
        sel = load_keypoint_selector(kp, top_m)
        note = (
            f"keypoint: {sel.model.cfg.num_keypoints} Transporter keypoints on the initial and "
            f"goal views, displacement-weighted mean of the top {sel.top_m}, snapped to the "
            f"graspable surface (model {kp})"
        )
        return sel, "keypoint", note
    if method == "predictor":
        pc = predictor_checkpoint or shipped_predictor_checkpoint(shape, stiffness_kpa)
        if pc is None:
            raise FileNotFoundError(
                f"mp_method predictor: no dense predictor for {shape} {stiffness_kpa} kPa; pass "
                "--mp-predictor RUN (from `deformernet train-mp-predictor`)"
            )
        note = f"predictor: dense per-point grasp scores, best graspable point (model {pc})"
        return load_predictor_selector(pc), "predictor", note
    regressor_checkpoint = regressor_checkpoint or shipped_regressor_checkpoint(
        shape, stiffness_kpa
    )
    if regressor_checkpoint is None:
        raise FileNotFoundError(
            f"mp_method regression: no regressor for {shape} {stiffness_kpa} kPa; pass "
            "--mp-regressor RUN (from `deformernet train-mp-regressor`)"
        )
    sel = load_regression_selector(regressor_checkpoint)
    note = f"regression: DeformerNet-encoder regressor (model {regressor_checkpoint}), snapped"
    return sel, "regression", note


__all__ = [
    "METHODS",
    "ORACLE_NOTE",
    "KeypointSelector",
    "MPInputs",
    "MPSelection",
    "OracleSelector",
    "PREDICTOR_ROLE",
    "PredictorSelector",
    "RandomSelector",
    "RegressionSelector",
    "candidates_from_cloud",
    "check_candidates",
    "default_top_m",
    "fixed_side_mask",
    "keypoint_heuristic",
    "load_keypoint_selector",
    "load_predictor_selector",
    "load_regression_selector",
    "resolve_selector",
    "shipped_keypoint_checkpoint",
    "shipped_predictor_checkpoint",
    "shipped_regressor_checkpoint",
    "snap_to_candidates",
]
