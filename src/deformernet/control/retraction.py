"""Surgical retraction: a goal cloud inferred from a plane, then shape servoing (docs/design.md 6).

Sign convention (used everywhere in this package): a plane is (n, d) with unit normal n, and a
point x is on its **goal side** when n.x + d > 0. Points with n.x + d <= 0 are on the wrong side:
the task is to move every point of the tissue's cloud to the goal side. `Plane.offset(delta)`
moves the plane `delta` metres into its goal side (n unchanged, d -> d - delta).

Goal inference (`infer_goal`), from a cloud and a plane:

1. The *target plane* is the plane offset by `offset` (3 cm) into the goal side.
2. Points with target signed distance <= 0 are *failed*; the others are *passed* and are kept
   exactly as they are.
3. A plane is fitted to the failed points by RANSAC (open3d `segment_plane`, 1 mm threshold,
   seeded). Its normal n_fit is oriented *up* (n_fit . up >= 0, `up` = +z: away from the table
   and the kidney the tissue lies on), so the failed part is lifted rather than pushed into its
   support; a fitted plane containing `up` is oriented towards the target normal instead.
4. The failed points are rotated by the minimal rotation taking n_fit to the target normal n_t:
   axis u = n_fit x n_t / |n_fit x n_t|, angle acos(n_fit . n_t). The rotation is about the
   line L where the fitted plane meets the target plane (direction u; rotating about it maps the
   fitted plane onto the target plane), through the pivot p = the orthogonal projection of the
   failed points' centroid onto L: x' = p + R (x - p).
5. Degenerate fits (fewer than 3 failed points, a collinear set, or n_fit parallel to n_t) have no
   such line; the failed points are then translated along n_t onto the target plane.
6. A rotated point that still lies less than `offset / 2` beyond the original plane (a failed
   region the fitted plane does not describe, e.g. strongly curved) is moved along n_t onto the
   target plane, and counted in `corrected`.

goal = passed points + transformed failed points (same count, same order as the input).

The loop (`Retraction.run`): if every point already passes, success with zero rounds; otherwise
up to `max_rounds` rounds, each inferring a goal (offset 3 cm, then 2 cm further each round) and
servoing to it for at most `servo.max_steps` steps; success as soon as no point of the current
cloud is on the wrong side of the un-offset plane.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np

from deformernet.config import COORDINATE, COUNT, POSITIVE, SEED, TIME_S, Range
from deformernet.control.servo import (
    EpisodeRecord,
    ServoConfig,
    ShapeServo,
    check_policy,
    encodes_goal,
    observe_cloud,
    policy_action,
)
from deformernet.geometry import check_cloud
from deformernet.geometry.validation import check_vector
from deformernet.robots.interface import Camera, Robot

_EPS = 1e-9


@dataclass(frozen=True)
class Plane:
    """A plane n.x + d = 0 with unit normal; the goal side is n.x + d > 0."""

    normal: tuple[float, float, float]
    d: float

    @classmethod
    def from_coefficients(cls, coefficients: Any) -> Plane:
        """From [nx, ny, nz, d] (any normal length: all four are divided by |n|)."""
        if isinstance(coefficients, Plane):
            coefficients = coefficients.coefficients()
        elif isinstance(coefficients, str):
            coefficients = parse_plane(coefficients)
        try:
            c = np.asarray(coefficients, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"plane: cannot read {coefficients!r} as 4 numbers ({exc})") from exc
        if c.shape != (4,):
            raise ValueError(f"plane: expected 4 numbers (nx ny nz d), got {c.size}")
        if not np.isfinite(c).all():
            raise ValueError(f"plane: contains NaN or infinity: {c.tolist()}")
        norm = float(np.linalg.norm(c[:3]))
        if norm < 1e-9:
            raise ValueError(
                f"plane: the normal {c[:3].tolist()} is zero; a plane needs a direction"
            )
        c = c / norm
        return cls(normal=(float(c[0]), float(c[1]), float(c[2])), d=float(c[3]))

    @property
    def n(self) -> np.ndarray:
        return np.asarray(self.normal, dtype=np.float64)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """n.x + d per point (m): positive on the goal side."""
        return np.asarray(points, dtype=np.float64) @ self.n + self.d

    def offset(self, delta: float) -> Plane:
        """The parallel plane `delta` metres into the goal side."""
        return Plane(self.normal, self.d - float(delta))

    def coefficients(self) -> list[float]:
        return [*self.normal, self.d]


def parse_plane(text: str) -> list[float]:
    """'nx ny nz d' (spaces or commas) -> four floats, with a message naming the input."""
    parts = text.replace(",", " ").split()
    try:
        values = [float(p) for p in parts]
    except ValueError as exc:
        raise ValueError(f"plane: cannot read {text!r} as 'nx ny nz d' ({exc})") from exc
    if len(values) != 4:
        raise ValueError(f"plane: expected 4 numbers 'nx ny nz d', got {len(values)} in {text!r}")
    return values


@dataclass
class Workspace:
    """Axis-aligned box (m) the tissue can be moved within; the default covers the PSM's reach
    around the retraction scene (table top to 25 cm)."""

    lower: Annotated[tuple[float, float, float], COORDINATE] = (-0.25, -0.25, 0.0)
    upper: Annotated[tuple[float, float, float], COORDINATE] = (0.25, 0.30, 0.25)

    def corners(self) -> np.ndarray:
        """The box's 8 corners (8, 3); raises if the box is empty or not finite."""
        lo, hi = check_vector(self.lower, "workspace.lower"), check_vector(self.upper, "upper")
        if not (lo < hi).all():
            raise ValueError(f"workspace: lower {lo.tolist()} must be below upper {hi.tolist()}")
        return np.array(list(itertools.product(*zip(lo, hi, strict=True))))


def check_plane(
    plane: Any,
    workspace: Workspace | None = None,
    offset: float = 0.03,
    fixed_points: np.ndarray | None = None,
) -> Plane:
    """Validate a retraction plane; returns it normalised.

    Raises ValueError for a zero or non-finite normal, for a plane whose goal side (offset by
    `offset`) does not reach into the workspace box (no point could ever get there), and for
    pinned `fixed_points` on the wrong side (they can never move). A plane every point already
    passes is valid: `Retraction.run` reports success with zero rounds.
    """
    p = Plane.from_coefficients(plane)
    ws = workspace or Workspace()
    reach = float(p.signed_distance(ws.corners()).max())
    if reach <= offset:
        raise ValueError(
            f"plane {np.round(p.coefficients(), 4).tolist()}: its goal side (n.x + d > "
            f"{offset:g} m) does not intersect the workspace box {list(ws.lower)}..{list(ws.upper)}"
            f" (farthest corner reaches {reach:.3f} m); no point could ever reach it"
        )
    if fixed_points is not None and len(fixed_points):
        sd = p.signed_distance(check_cloud(fixed_points, "fixed points"))
        bad = int((sd <= 0).sum())
        if bad:
            raise ValueError(
                f"plane {np.round(p.coefficients(), 4).tolist()}: {bad} of {len(sd)} pinned "
                f"(fixed) points lie on its wrong side (down to {sd.min() * 1000:.1f} mm) and "
                "can never move; no retraction can pass it"
            )
    return p


def rotation_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation about a unit axis by `angle` (rad)."""
    u = np.asarray(axis, dtype=np.float64)
    u = u / np.linalg.norm(u)
    k = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


@dataclass
class GoalInference:
    """A goal cloud and how it was made from the input cloud (for tests, oracles and plots)."""

    goal: np.ndarray
    passed: np.ndarray
    """Boolean mask of the input points already beyond the target plane (kept unchanged)."""
    plane: Plane
    target_plane: Plane
    method: Literal["none", "rotation", "translation"]
    """none: nothing failed; rotation: steps 3-4; translation: the degenerate case (step 5)."""
    fitted_normal: np.ndarray | None = None
    """RANSAC plane normal of the failed points, oriented as in step 3."""
    fitted_d: float | None = None
    inliers: int = 0
    axis: np.ndarray | None = None
    angle: float = 0.0
    pivot: np.ndarray | None = None
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Used by method 'translation' only (added to every failed point)."""
    corrected: int = 0
    """Transformed points moved onto the target plane by step 6."""

    @property
    def failed(self) -> np.ndarray:
        return ~self.passed

    def transform(self, points: np.ndarray) -> np.ndarray:
        """Where the rigid part of the inference (rotation or translation) takes `points`
        (step 6 not applied): the goal position of a failed point, e.g. the grasped one."""
        pts = np.asarray(points, dtype=np.float64)
        if self.method == "rotation":
            return self.pivot + (pts - self.pivot) @ self.rotation.T
        if self.method == "translation":
            return pts + self.translation
        return pts.copy()

    def summary(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "failed": int(self.failed.sum()),
            "passed": int(self.passed.sum()),
            "target_plane": self.target_plane.coefficients(),
            "fitted_normal": None if self.fitted_normal is None else self.fitted_normal.tolist(),
            "inliers": self.inliers,
            "angle_deg": float(np.degrees(self.angle)),
            "pivot": None if self.pivot is None else self.pivot.tolist(),
            "corrected": self.corrected,
        }


def _ransac_plane(
    points: np.ndarray, threshold: float, iterations: int, seed: int
) -> tuple[np.ndarray, float, int] | None:
    """open3d RANSAC plane (unit normal, d, inlier count), or None for a degenerate set."""
    import open3d as o3d

    if len(points) < 3:
        return None
    centred = points - points.mean(axis=0)
    if np.linalg.matrix_rank(centred, tol=1e-6) < 2:
        return None  # all on one line (or one point): no unique plane
    o3d.utility.random.seed(int(seed))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    model, inliers = pcd.segment_plane(float(threshold), 3, int(iterations))
    model = np.asarray(model, dtype=np.float64)
    norm = np.linalg.norm(model[:3])
    if not np.isfinite(model).all() or norm < 1e-9:
        return None
    return model[:3] / norm, float(model[3] / norm), len(inliers)


def infer_goal(
    cloud: np.ndarray,
    plane: Any,
    offset: float = 0.03,
    ransac_threshold: float = 0.001,
    ransac_iterations: int = 1000,
    seed: int = 0,
    up: tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> GoalInference:
    """The goal cloud for retracting `cloud` past `plane` (see the module docstring, steps 1-6).

    Deterministic for a given seed (the RANSAC sampling is seeded).
    """
    pts = check_cloud(cloud, "cloud", min_points=1)
    p = Plane.from_coefficients(plane)
    if not (np.isfinite(offset) and offset > 0):
        raise ValueError(f"offset: must be a positive distance (m), got {offset}")
    if not ransac_threshold > 0:
        raise ValueError(f"ransac_threshold: must be positive (m), got {ransac_threshold}")
    up_v = check_vector(up, "up")
    target = p.offset(offset)
    n_t = target.n
    passed = target.signed_distance(pts) > 0
    failed_pts = pts[~passed]
    if len(failed_pts) == 0:
        return GoalInference(pts.copy(), passed, p, target, "none")
    fit = _ransac_plane(failed_pts, ransac_threshold, ransac_iterations, seed)
    info: dict[str, Any] = {}
    method: Literal["rotation", "translation"] = "translation"
    if fit is not None:
        n_fit, d_fit, inliers = fit
        if abs(n_fit @ up_v) > 1e-6:
            sign = 1.0 if n_fit @ up_v > 0 else -1.0
        else:
            sign = 1.0 if n_fit @ n_t >= 0 else -1.0
        n_fit, d_fit = sign * n_fit, sign * d_fit
        info.update(fitted_normal=n_fit, fitted_d=d_fit, inliers=inliers)
        cross = np.cross(n_fit, n_t)
        if np.linalg.norm(cross) > 1e-6:
            method = "rotation"
    goal = pts.copy()
    if method == "rotation":
        axis = cross / np.linalg.norm(cross)
        cos = float(np.clip(n_fit @ n_t, -1.0, 1.0))
        angle = float(np.arccos(cos))
        rot = rotation_matrix(axis, angle)
        # Pivot: the point of L = {fitted plane} & {target plane} nearest the failed centroid,
        # c + a n_fit + b n_t with [[1, cos], [cos, 1]] [a, b] = -[n_fit.c + d_fit, n_t.c + d_t].
        c = failed_pts.mean(axis=0)
        gram = np.array([[1.0, cos], [cos, 1.0]])
        rhs = -np.array([n_fit @ c + d_fit, n_t @ c + target.d])
        a, b = np.linalg.solve(gram, rhs)
        pivot = c + a * n_fit + b * n_t
        moved = pivot + (failed_pts - pivot) @ rot.T
        info.update(axis=axis, angle=angle, pivot=pivot, rotation=rot)
    else:
        shift = -target.signed_distance(failed_pts).min() * n_t
        moved = failed_pts + shift
        info.update(translation=shift)
    short = p.signed_distance(moved) < 0.5 * offset
    if short.any():
        moved[short] -= target.signed_distance(moved[short])[:, None] * n_t
    goal[~passed] = moved
    return GoalInference(goal, passed, p, target, method, corrected=int(short.sum()), **info)


# ----------------------------------------------------------------------------------------------
# The evaluation planes
# ----------------------------------------------------------------------------------------------

PLANE_FAMILIES: dict[str, tuple[tuple[float, float, float], tuple[float, float]]] = {
    "y": ((0.0, 1.0, 0.0), (-0.04, 0.01)),
    "x+y": ((1.0, 1.0, 0.0), (-0.053, -0.0035)),
    "-x+y": ((-1.0, 1.0, 0.0), (-0.053, -0.018)),
}
"""name -> (normal before normalising, range of s in metres). A plane of a family is
n.(x - c) = s with c the tissue's centre, i.e. d = -(n.c) - s; goal side n.(x - c) > s.

The ranges are the original's planes [0,1,0,U(0.45,0.50)], [1,1,0,U(0.38,0.45)],
[-1,1,0,U(0.45,0.50)] re-expressed as the plane's signed offset from the tissue centre (the
original's tissue pose (0.035, -0.49) read as its centre) along the goal-side normal. The
original counted n.x + d > 0 as failed, so its goal side was -n; its frame is ours turned half a
turn about z (hinge towards -y there, towards +y here), which maps those goal-side normals onto
+[0,1,0], +[1,1,0], +[-1,1,0]. Every range keeps the plane inside the tissue and the hinge
corners at least 1.7 cm on the goal side."""


def sample_plane(family: str, rng: np.random.Generator, center: np.ndarray) -> Plane:
    """A random plane of `family` (PLANE_FAMILIES) placed relative to the tissue centre."""
    if family not in PLANE_FAMILIES:
        raise ValueError(
            f"family: unknown plane family {family!r}; choose one of {', '.join(PLANE_FAMILIES)}"
        )
    normal, (lo, hi) = PLANE_FAMILIES[family]
    n = np.asarray(normal, dtype=np.float64)
    n /= np.linalg.norm(n)
    c = check_vector(center, "tissue centre")
    s = float(rng.uniform(lo, hi))
    return Plane.from_coefficients([*n, -(n @ c) - s])


# ----------------------------------------------------------------------------------------------
# Scripted policies (tests, `--policy oracle`, and a baseline)
# ----------------------------------------------------------------------------------------------


class GoalPointOracle:
    """Moves the tool straight towards where the goal inference takes the grasped point.

    It knows the manipulation point and the inference's rotation (`set_inference`), i.e. more than
    a learned policy does: a scripted reference that exercises the loop, not a result.
    """

    def __init__(self, robot: Robot, manipulation_point: np.ndarray, max_step: float = 0.03):
        self.robot = robot
        self.point = check_vector(manipulation_point, "manipulation point")
        self.max_step = float(max_step)
        self.target: np.ndarray | None = None

    def set_inference(self, inference: GoalInference) -> None:
        self.target = inference.transform(self.point[None])[0]

    def set_goal(self, goal: np.ndarray) -> None:  # the target comes from set_inference
        pass

    def predict(self, current: np.ndarray) -> np.ndarray:
        if self.target is None:
            raise RuntimeError("GoalPointOracle: call set_inference(inference) first")
        step = self.target - np.asarray(self.robot.tool_position(), dtype=np.float64)
        return np.clip(step, -self.max_step, self.max_step)


class PlaneNormalPolicy:
    """Moves the tool along the plane normal, tilted up by `lift` (a fold, not a drag)."""

    def __init__(self, plane: Any, step: float = 0.02, lift: float = 0.5):
        p = Plane.from_coefficients(plane)
        v = p.n + lift * np.array([0.0, 0.0, 1.0])
        self.dx = step * v / np.linalg.norm(v)

    def __call__(self, current: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return self.dx.copy()


# ----------------------------------------------------------------------------------------------
# The retraction loop
# ----------------------------------------------------------------------------------------------


def fraction_beyond(cloud: np.ndarray, plane: Plane) -> float:
    """Share of the cloud's points on the goal side of the plane (1.0 = retracted)."""
    return float(np.mean(plane.signed_distance(cloud) > 0))


@dataclass
class RetractionConfig:
    """The original's constants: offset 3 cm, +2 cm per new goal, at most 10 goals."""

    offset: Annotated[float, Range(ge=0, le=1)] = 0.03
    """First goal: the plane moved this far (m) into its goal side."""
    shift: Annotated[float, Range(ge=0, le=1)] = 0.02
    """Each further round moves the target plane this much further (m)."""
    max_rounds: Annotated[int, COUNT] = 10
    """Most goals inferred for one plane."""
    goal_from: Literal["initial", "current"] = "initial"
    """Regenerate goals from the initial cloud (the original) or from the current one."""
    ransac_threshold: Annotated[float, POSITIVE] = 0.001
    ransac_iterations: Annotated[int, COUNT] = 1000
    seed: Annotated[int, SEED] = 0
    time_limit_s: Annotated[float | None, TIME_S] = None
    """Wall-clock limit per plane (the original used 2 min); None = no limit (reproducible)."""
    workspace: Workspace = field(default_factory=Workspace)
    servo: ServoConfig = field(default_factory=lambda: ServoConfig(max_steps=3))
    """Servoing to each goal; max_steps 3 is the original's executions per goal."""

    def validate(self) -> None:
        if not (self.offset > 0 and self.shift >= 0):
            raise ValueError(
                f"offset/shift: need offset > 0 and shift >= 0, got {self.offset}, {self.shift}"
            )
        if self.max_rounds < 1:
            raise ValueError(f"max_rounds: must be >= 1, got {self.max_rounds}")


@dataclass
class RoundRecord:
    offset: float
    inference: dict[str, Any]
    servo: dict[str, Any]
    fraction_beyond: float
    goal: np.ndarray


@dataclass
class RetractionResult:
    plane: Plane
    success: bool
    rounds: int
    fraction_beyond: float
    initial_fraction_beyond: float
    seconds: float
    stop_reason: str
    steps: int
    round_records: list[RoundRecord] = field(default_factory=list)
    initial_cloud: np.ndarray | None = None
    final_cloud: np.ndarray | None = None

    def summary(self) -> dict[str, Any]:
        return {
            "plane": self.plane.coefficients(),
            "success": self.success,
            "rounds": self.rounds,
            "steps": self.steps,
            "fraction_beyond": self.fraction_beyond,
            "initial_fraction_beyond": self.initial_fraction_beyond,
            "seconds": self.seconds,
            "stop_reason": self.stop_reason,
            "round_details": [
                {
                    "offset": r.offset,
                    "fraction_beyond": r.fraction_beyond,
                    "inference": r.inference,
                    "servo": r.servo,
                }
                for r in self.round_records
            ],
        }


class _UntilPassed:
    """Wraps a policy: returns a zero step (the servo loop then stops) once the plane is passed."""

    def __init__(self, policy: Any, plane: Plane) -> None:
        self.policy = policy
        self.plane = plane
        self.goal: np.ndarray | None = None
        self.passed = False

    def set_goal(self, goal: np.ndarray) -> None:
        self.goal = goal
        if encodes_goal(self.policy):
            self.policy.set_goal(goal)

    def predict(self, current: np.ndarray) -> np.ndarray:
        if fraction_beyond(current, self.plane) >= 1.0:
            self.passed = True
            return np.zeros(3)
        return policy_action(self.policy, current, self.goal)


class Retraction:
    """Retract the observed tissue past a plane with any servo policy (DeformerNet, scripted)."""

    def __init__(
        self,
        policy: Any,
        robot: Robot,
        camera: Camera,
        config: RetractionConfig | None = None,
        observer: Any | None = None,
    ) -> None:
        self.policy = check_policy(policy)
        self.robot = robot
        self.camera = camera
        self.config = config or RetractionConfig()
        self.config.validate()
        self.observer = observer
        """Passed to each round's ShapeServo (see control.servo.StepObserver)."""

    def observe(self) -> np.ndarray:
        return observe_cloud(self.camera, self.config.servo.cloud_points)

    def run(self, plane: Any, fixed_points: np.ndarray | None = None) -> RetractionResult:
        """Retract until no cloud point is on the wrong side of `plane`, or rounds run out."""
        cfg = self.config
        p = check_plane(plane, cfg.workspace, cfg.offset, fixed_points)
        t0 = time.perf_counter()
        initial = self.observe()
        first = fraction_beyond(initial, p)
        res = RetractionResult(p, False, 0, first, first, 0.0, "", 0, initial_cloud=initial)
        current = initial
        if first >= 1.0:
            res.success, res.stop_reason = True, "already_passed"
        wrapped = _UntilPassed(self.policy, p)
        servo = ShapeServo(wrapped, self.robot, self.camera, cfg.servo, observer=self.observer)
        while not res.success:
            if res.rounds >= cfg.max_rounds:
                res.stop_reason = "max_rounds"
                break
            if cfg.time_limit_s is not None and time.perf_counter() - t0 > cfg.time_limit_s:
                res.stop_reason = "time_limit"
                break
            offset = cfg.offset + cfg.shift * res.rounds
            source = initial if cfg.goal_from == "initial" else current
            inf = infer_goal(
                source,
                p,
                offset,
                cfg.ransac_threshold,
                cfg.ransac_iterations,
                cfg.seed + res.rounds,
            )
            if hasattr(self.policy, "set_inference"):
                self.policy.set_inference(inf)
            rec: EpisodeRecord = servo.run(inf.goal)
            res.rounds += 1
            res.steps += rec.steps
            current = self.observe()
            frac = fraction_beyond(current, p)
            res.round_records.append(
                RoundRecord(offset, inf.summary(), rec.summary(), frac, inf.goal)
            )
            res.fraction_beyond = frac
            if frac >= 1.0:
                res.success, res.stop_reason = True, "passed"
        res.final_cloud = current
        res.seconds = time.perf_counter() - t0
        return res


__all__ = [
    "PLANE_FAMILIES",
    "GoalInference",
    "GoalPointOracle",
    "Plane",
    "PlaneNormalPolicy",
    "Retraction",
    "RetractionConfig",
    "RetractionResult",
    "Workspace",
    "check_plane",
    "fraction_beyond",
    "infer_goal",
    "parse_plane",
    "rotation_matrix",
    "sample_plane",
]
