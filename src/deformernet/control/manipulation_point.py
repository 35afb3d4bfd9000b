"""Where to grasp: choose the manipulation point from the initial and the goal cloud only.

Five methods, one interface (`select(MPInputs) -> MPSelection`), registered by name in
`SELECTORS` (the `--mp-method` values; `auto` is a rule over the model-based ones, never the
oracle):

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

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from deformernet.control.config import REGRASP_RADIUS_MM, GraspModels
from deformernet.geometry import check_cloud
from deformernet.geometry.sampling import resample_order_free
from deformernet.geometry.validation import check_object_cloud
from deformernet.models.deformernet import MPRegressor
from deformernet.models.grasp import (
    check_candidates,
    default_top_m,
    keypoint_choice,
    snap_to_candidates,
)
from deformernet.models.keypoints import (
    KeypointNet,
    PinholeView,
    camera_view,
    check_organized,
    organize_cloud,
)
from deformernet.models.mp_predictor import MPPredictor
from deformernet.models.zoo import shipped_checkpoint, shipped_generalist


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
    exclude: np.ndarray | None = None
    """(T, 3) points already tried (a re-grasp after a miss): the answer lies at least
    `exclude_radius` from each. Only the methods that rank points (`ranks`) accept it."""
    exclude_radius: float = REGRASP_RADIUS_MM / 1e3
    """Metres; the default is `control.config.REGRASP_RADIUS_MM`, a little over the
    predictor's label width (sigma 10 mm)."""

    def far_from_tried(self, points: np.ndarray) -> np.ndarray:
        """Mask over `points` (P, 3): True where at least `exclude_radius` from every tried one."""
        if self.exclude is None or len(self.exclude) == 0:
            return np.ones(len(points), dtype=bool)
        if not (np.isfinite(self.exclude_radius) and self.exclude_radius > 0):
            raise ValueError(f"exclude_radius: must be positive, got {self.exclude_radius!r}")
        tried = check_cloud(self.exclude, "tried points", min_points=1)
        d2 = ((points[:, None, :] - tried[None, :, :]) ** 2).sum(axis=-1).min(axis=1)
        return d2 >= self.exclude_radius**2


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
    """A manipulation-point method: the initial and goal clouds in, one candidate out.

    `ranks`: the method orders every point, so it can name the next-best one away from the
    points already tried (`MPInputs.exclude`, a re-grasp after a miss); the others give one
    point and refuse `exclude`.
    """

    method: str
    ranks: bool

    def select(self, inputs: MPInputs) -> MPSelection: ...


class NoPointLeft(ValueError):
    """Every scored point lies within `exclude_radius` of a point already tried."""


def _one_point_only(inputs: MPInputs, method: str) -> None:
    """A method with one answer cannot honour `exclude` (it would return the same point)."""
    if inputs.exclude is not None:
        raise ValueError(
            f"mp_method {method}: gives one point, not a ranking, so it cannot re-grasp "
            "elsewhere (the predictor and random methods can)"
        )


@dataclass(frozen=True)
class SelectorRequest:
    """What `--mp-method` resolution knows: the object type and the models the caller gave."""

    shape: str
    stiffness_kpa: int
    keypoint_checkpoint: str | os.PathLike[str] | None = None
    regressor_checkpoint: str | os.PathLike[str] | None = None
    predictor_checkpoint: str | os.PathLike[str] | None = None
    top_m: int | None = None
    seed: int = 0
    generic: bool = False
    """The object is a family or mesh the user gave (`--object`), not the `shape` primitive:
    `auto` then uses the generalist models, not the ones shipped for `shape`."""


# -- shared pieces -----------------------------------------------------------------------------
# check_candidates, snap_to_candidates, default_top_m, keypoint_heuristic, fixed_side_mask and
# candidates_from_cloud live in models.grasp (training validates with them too); re-exported.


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
    ranks = False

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
        _one_point_only(inputs, self.method)
        cand = check_candidates(inputs.candidates)
        init_c = check_object_cloud(inputs.initial_cloud, "initial cloud")
        goal_c = check_object_cloud(inputs.goal_cloud, "goal cloud")
        size = self.model.cfg.image_size
        org_a = _organized(inputs.initial_organized, init_c, self.view, size, "initial")
        org_b = _organized(inputs.goal_organized, goal_c, self.view, size, "goal")
        c = keypoint_choice(self.model, org_a, org_b, self.top_m)
        point, idx = snap_to_candidates(c.point, cand)
        details = {
            "num_keypoints": int(len(c.initial_keypoints)),
            "top_m": self.top_m,
            "keypoints_initial": c.initial_keypoints.tolist(),
            "keypoints_goal": c.goal_keypoints.tolist(),
            "keypoints_initial_uv": c.initial_uv.tolist(),
            "keypoints_goal_uv": c.goal_uv.tolist(),
            "displacement_mm": (np.linalg.norm(c.displacement, axis=1) * 1000).tolist(),
            "selected_keypoints": c.chosen.tolist(),
        }
        return MPSelection(point, idx, c.point, self.method, details)

    @classmethod
    def from_request(cls, req: SelectorRequest) -> tuple[KeypointSelector, str]:
        """The given keypoint model, else the one shipped for the object type."""
        kp = req.keypoint_checkpoint or shipped_keypoint_checkpoint(req.shape, req.stiffness_kpa)
        if kp is None:
            raise FileNotFoundError(
                f"mp_method keypoint: no keypoint model for {req.shape} {req.stiffness_kpa} kPa; "
                "train one with `deformernet train-keypoints` and pass --keypoint-checkpoint RUN"
            )
        sel = load_keypoint_selector(kp, req.top_m)
        note = (
            f"keypoint: {sel.model.cfg.num_keypoints} Transporter keypoints on the initial and "
            f"goal views, displacement-weighted mean of the top {sel.top_m}, snapped to the "
            f"graspable surface (model {kp})"
        )
        return sel, note


def prepare_cloud(cloud: object, num_points: int, name: str) -> np.ndarray:
    """Validated (an object cloud in metres: finite, distinct points, a plausible extent),
    FPS-resampled float32 (num_points, 3) cloud (order-free start)."""
    return resample_order_free(check_object_cloud(cloud, name), num_points, name=name)


def _pair_forward(
    model: torch.nn.Module, num_points: int, initial_cloud: np.ndarray, goal_cloud: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(the initial cloud as prepared, (num_points, 3) float32; the model's output, float64):
    one (initial, goal) pair, both checked and resampled, through a two-cloud model on its
    device."""
    a = prepare_cloud(initial_cloud, num_points, "initial cloud")
    b = prepare_cloud(goal_cloud, num_points, "goal cloud")
    dev = next(model.parameters()).device
    out = model(torch.from_numpy(a).unsqueeze(0).to(dev), torch.from_numpy(b).unsqueeze(0).to(dev))
    return a, out[0].double().cpu().numpy()


def _model_checkpoint(
    req: SelectorRequest,
    given: Path | None,
    shipped: Callable[[str, int], Path | None],
    method: str,
    what: str,
    flag: str,
) -> Path:
    """The given checkpoint, else the one shipped for the request's object type; else a
    FileNotFoundError naming the method, `what` is missing, the option `--<flag>` and the
    command `deformernet train-<flag>` that makes one."""
    path = given or shipped(req.shape, req.stiffness_kpa)
    if path is None:
        raise FileNotFoundError(
            f"mp_method {method}: no {what} for {req.shape} {req.stiffness_kpa} kPa; "
            f"pass --{flag} RUN (from `deformernet train-{flag}`)"
        )
    return path


class RegressionSelector:
    """DeformerNet encoder + 3-output head: (initial, goal) -> point - centroid(initial)."""

    method = "regression"
    ranks = False

    def __init__(self, model: torch.nn.Module, label_scale: float = 1000.0) -> None:
        self.model = model.eval()
        self.label_scale = float(label_scale)
        self.num_points = int(model.cfg.encoder.num_points)

    @torch.no_grad()
    def predict(self, initial_cloud: np.ndarray, goal_cloud: np.ndarray) -> np.ndarray:
        """The regressed point (3,) in metres, not snapped."""
        a, out = _pair_forward(self.model, self.num_points, initial_cloud, goal_cloud)
        offset = out / self.label_scale
        if not np.isfinite(offset).all():
            raise FloatingPointError(f"regressor output is not finite: {offset.tolist()}")
        return a.astype(np.float64).mean(axis=0) + offset

    def select(self, inputs: MPInputs) -> MPSelection:
        _one_point_only(inputs, self.method)
        cand = check_candidates(inputs.candidates)
        raw = self.predict(inputs.initial_cloud, inputs.goal_cloud)
        point, idx = snap_to_candidates(raw, cand)
        return MPSelection(point, idx, raw, self.method)

    @classmethod
    def from_request(cls, req: SelectorRequest) -> tuple[RegressionSelector, str]:
        """The given regressor, else the one shipped for the object type."""
        reg = _model_checkpoint(
            req,
            req.regressor_checkpoint,
            shipped_regressor_checkpoint,
            cls.method,
            "regressor",
            "mp-regressor",
        )
        note = f"regression: DeformerNet-encoder regressor (model {reg}), snapped"
        return load_regression_selector(reg), note


class PredictorSelector:
    """Dense predictor: a logit per point of the (resampled) initial cloud, given the goal.

    Candidate rule: every candidate belongs to its nearest scored point, and only scored points
    that some candidate belongs to may win (the others, e.g. on the fixed side, are masked). The
    answer is the winning point's nearest candidate among those that belong to it, so it is
    always a candidate, exactly as for the other methods. With points already tried
    (`MPInputs.exclude`), both the scored point and the candidate answered keep
    `exclude_radius` from each of them.
    """

    method = "predictor"
    ranks = True

    def __init__(self, model: torch.nn.Module) -> None:
        self.model = model.eval()
        self.num_points = int(model.cfg.encoder.num_points)

    @torch.no_grad()
    def scores(
        self, initial_cloud: np.ndarray, goal_cloud: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(scored points (P, 3): the initial cloud FPS-resampled, float64; their logits (P,),
        or (P, 2) for a two-arm predictor)."""
        a, out = _pair_forward(self.model, self.num_points, initial_cloud, goal_cloud)
        if not np.isfinite(out).all():
            raise FloatingPointError("predictor output is not finite")
        return a.astype(np.float64), out

    def select(self, inputs: MPInputs) -> MPSelection:
        from scipy.spatial import cKDTree

        cand = check_candidates(inputs.candidates)
        pts, logits = self.scores(inputs.initial_cloud, inputs.goal_cloud)
        if logits.ndim != 1:
            raise ValueError(
                "predictor: this dense predictor scores a two-arm pair (arms 2); one grasp "
                "point needs a one-arm predictor (or, for two arms, --pair-method pair-joint)"
            )
        owner = cKDTree(pts).query(cand)[1]  # each candidate's nearest scored point
        graspable = np.zeros(len(pts), dtype=bool)
        graspable[owner] = True
        # The exclusion holds for the answer itself: a scored point far from the tried ones can
        # own candidates near them (where the view covers the surface sparsely), so only its
        # far candidates may answer, and a point owning none of those cannot win.
        cand_far = inputs.far_from_tried(cand)
        open_owner = np.zeros(len(pts), dtype=bool)
        open_owner[owner[cand_far]] = True
        allowed = open_owner & inputs.far_from_tried(pts)
        if not allowed.any():
            raise NoPointLeft(
                "predictor: every graspable point lies within "
                f"{inputs.exclude_radius * 1e3:g} mm of a point already tried"
            )
        best = int(np.argmax(np.where(allowed, logits, -np.inf)))
        mine = np.flatnonzero((owner == best) & cand_far)
        idx = int(mine[np.argmin(((cand[mine] - pts[best]) ** 2).sum(axis=1))])
        prob = np.exp(logits - logits.max())
        prob /= prob.sum()
        details = {
            "score": float(logits[best]),
            "probability": float(prob[best]),
            "scored_points": int(len(pts)),
            "graspable_points": int(graspable.sum()),
            "excluded_points": int((graspable & ~allowed).sum()),
            "best_point_unmasked": pts[int(np.argmax(logits))].tolist(),
        }
        return MPSelection(cand[idx].copy(), idx, pts[best].copy(), self.method, details)

    @classmethod
    def from_request(cls, req: SelectorRequest) -> tuple[PredictorSelector, str]:
        """The given predictor, else the type's shipped one, else the shipped generalist."""
        pc = _model_checkpoint(
            req,
            req.predictor_checkpoint,
            shipped_predictor_checkpoint,
            cls.method,
            "dense predictor",
            "mp-predictor",
        )
        note = f"predictor: dense per-point grasp scores, best graspable point (model {pc})"
        return load_predictor_selector(pc), note


class RandomSelector:
    """A uniformly random candidate; seeded, so a run is reproducible."""

    method = "random"
    ranks = True

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def select(self, inputs: MPInputs) -> MPSelection:
        cand = check_candidates(inputs.candidates)
        allowed = np.flatnonzero(inputs.far_from_tried(cand))
        if not len(allowed):
            raise NoPointLeft(
                f"random: every candidate lies within {inputs.exclude_radius * 1e3:g} mm of a "
                "point already tried"
            )
        idx = int(allowed[self.rng.integers(len(allowed))])
        return MPSelection(cand[idx].copy(), idx, cand[idx].copy(), self.method)

    @classmethod
    def from_request(cls, req: SelectorRequest) -> tuple[RandomSelector, str]:
        return cls(req.seed), "random: a uniformly random graspable point"


class OracleSelector:
    """The point that generated the goal (known in simulation only), snapped like the others.

    Chosen only by name (`--mp-method oracle`), never by `auto`. Without a point it stands for
    "keep the grasp that made the goal": `resolve_selector` then hands its callers None.
    """

    method = "oracle"
    ranks = False

    def __init__(self, point: np.ndarray | None = None) -> None:
        self.point = None if point is None else np.asarray(point, dtype=np.float64).reshape(3)

    def select(self, inputs: MPInputs) -> MPSelection:
        _one_point_only(inputs, self.method)
        if self.point is None:
            raise RuntimeError("OracleSelector: the true manipulation point is not set")
        point, idx = snap_to_candidates(self.point, inputs.candidates)
        return MPSelection(point, idx, self.point.copy(), self.method)

    @classmethod
    def from_request(cls, req: SelectorRequest) -> tuple[OracleSelector, str]:
        return cls(), ORACLE_NOTE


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
    model = KeypointNet.from_pretrained(path, device)
    return KeypointSelector(model, top_m, camera_view(model.info))


def load_regression_selector(
    path: str | os.PathLike[str], device: str = "cpu"
) -> RegressionSelector:
    """A RegressionSelector from a `train-mp-regressor` run or model folder."""
    model = MPRegressor.from_pretrained(path, device)
    scale = float(model.info.get("labels", {}).get("scale_from_metres", 1000.0))
    return RegressionSelector(model, scale)


def load_predictor_selector(path: str | os.PathLike[str], device: str = "cpu") -> PredictorSelector:
    """A PredictorSelector from a `train-mp-predictor` run or checkpoint folder."""
    return PredictorSelector(MPPredictor.from_pretrained(path, device))


ORACLE_NOTE = "oracle: the manipulation point that generated the goal"

SELECTORS: dict[str, type[Any]] = {
    "oracle": OracleSelector,
    "keypoint": KeypointSelector,
    "regression": RegressionSelector,
    "predictor": PredictorSelector,
    "random": RandomSelector,
}
"""`--mp-method` name -> selector class; each builds itself with `from_request(request)`."""
METHODS = tuple(SELECTORS)
AUTO = "auto"
"""Not a selector: the rule of `auto_method` over the model-based selectors."""


def check_method(method: str) -> str:
    """`method` if it is `auto` or a registered selector, else one ValueError line naming them."""
    if method != AUTO and method not in SELECTORS:
        raise ValueError(f"mp_method: {method!r}; choose auto or one of {METHODS}")
    return method


def auto_method(req: SelectorRequest) -> tuple[str, SelectorRequest]:
    """What `auto` picks: (method, the request with the chosen model filled in); never the
    oracle, which is chosen only by name.

    A model given by the caller (dense predictor, then keypoint model, then regressor), else the
    dense predictor shipped for the object type, else the shipped generalist dense predictor,
    which covers every object. Shipped keypoint models and regressors are used only when named
    (`--mp-method keypoint|regression`): the regressor cannot re-grasp and, measured on fresh
    seeds outside the training sizes and from other camera poses, fell far behind the dense
    predictor (docs/manipulation_point.md). With `req.generic` (the user gave an object family
    or a mesh) the type's own shipped models are skipped: the generalist serves the object.
    With no model at all it is an error that says how to add one or to name the oracle.
    """
    shape, k = req.shape, req.stiffness_kpa
    given = [
        ("predictor", req.predictor_checkpoint),
        ("keypoint", req.keypoint_checkpoint),
        ("regression", req.regressor_checkpoint),
    ]
    own = None if req.generic else shipped_checkpoint(shape, k, "mp_predictor")
    shipped = [("predictor", own), ("predictor", shipped_generalist("mp_predictor"))]
    found = next(((m, c) for m, c in given + shipped if c is not None), None)
    if found is None:
        raise FileNotFoundError(
            f"mp_method auto: no grasp model for {shape} {k} kPa (no dense "
            "predictor, keypoint model or regressor given or shipped); pass --mp-predictor "
            "RUN, or name --mp-method oracle to grasp where the simulator made the goal"
        )
    method, checkpoint = found
    field_of = {
        "predictor": "predictor_checkpoint",
        "keypoint": "keypoint_checkpoint",
        "regression": "regressor_checkpoint",
    }
    return method, dataclasses.replace(req, **{field_of[method]: checkpoint})


def build_selector(method: str, req: SelectorRequest) -> tuple[Selector, str, str]:
    """(selector, the method used, a one-line note for results files) from the registry; the
    oracle is an `OracleSelector` here (without a point: keep the goal's own grasp)."""
    check_method(method)
    if method == AUTO:
        method, req = auto_method(req)
    selector, note = SELECTORS[method].from_request(req)
    return selector, method, note


def resolve_selector(
    method: str,
    shape: str,
    stiffness_kpa: int,
    keypoint_checkpoint: str | os.PathLike[str] | None = None,
    regressor_checkpoint: str | os.PathLike[str] | None = None,
    top_m: int | None = None,
    seed: int = 0,
    predictor_checkpoint: str | os.PathLike[str] | None = None,
    generic: bool = False,
) -> tuple[Selector | None, str, str]:
    """(selector or None for the oracle, the method used, a one-line note for results files).

    `build_selector` with the request spelled out; the oracle comes back as None because its
    callers (the episode runners) then keep the grasp that made the goal. `method="auto"` never
    uses the oracle (see `auto_method`).
    """
    req = SelectorRequest(
        shape,
        stiffness_kpa,
        keypoint_checkpoint,
        regressor_checkpoint,
        predictor_checkpoint,
        top_m,
        seed,
        generic,
    )
    selector, method, note = build_selector(method, req)
    if isinstance(selector, OracleSelector) and selector.point is None:
        return None, method, note
    return selector, method, note


def resolve_grasp(
    grasp: GraspModels,
    shape: str,
    stiffness_kpa: int,
    seed: int = 0,
    method: str | None = None,
    generic: bool = False,
) -> tuple[Selector | None, str, str]:
    """`resolve_selector` for a command's grasp block (`--mp-method` and its models); `method`
    overrides the block's own (a `GraspModels` block has none: `evaluate mp` names each);
    `generic`: the object is one the user gave (`--object`), served by the generalist models."""
    return resolve_selector(
        method if method is not None else getattr(grasp, "mp_method", AUTO),
        shape,
        stiffness_kpa,
        grasp.keypoint_checkpoint,
        grasp.mp_regressor,
        grasp.mp_top_m,
        seed,
        predictor_checkpoint=grasp.mp_predictor,
        generic=generic,
    )


__all__ = [
    "resolve_grasp",
    "AUTO",
    "METHODS",
    "ORACLE_NOTE",
    "SELECTORS",
    "KeypointSelector",
    "MPInputs",
    "MPSelection",
    "NoPointLeft",
    "OracleSelector",
    "PredictorSelector",
    "RandomSelector",
    "RegressionSelector",
    "Selector",
    "SelectorRequest",
    "auto_method",
    "build_selector",
    "check_method",
    "load_keypoint_selector",
    "load_predictor_selector",
    "load_regression_selector",
    "resolve_selector",
    "shipped_keypoint_checkpoint",
    "shipped_predictor_checkpoint",
    "shipped_regressor_checkpoint",
]
