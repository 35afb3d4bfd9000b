"""The fine phase of the servo loop: the last millimetres to a tight tolerance.

Near the goal the network's move is about as large as its error (validation mean 8.5 mm against
a median move of 19 mm), and the loop's own stop rule (`ServoConfig.min_action`) ends the
episode as soon as every axis of a predicted move is under 5 mm: the small moves a 3 mm goal
needs are never made. Once chamfer_paper falls below `switch` x the loop's tolerance, the fine
phase may, each behind its own option:

* correct the network's move with a local deformation Jacobian estimated online from this
  episode's own moves (`jacobian_weight`; `BroydenJacobian`, `ShapeFeature`, `dls_step`);
* shrink the move with the remaining error (`step_shrink`, `step_scale`);
* stop on the chamfer actually achieved instead of the size of the predicted move
  (`chamfer_stop`, on by default: moves below `min_action` are made while chamfer_paper keeps
  improving);
* end at the best shape seen rather than the last (`return_to_best`);
* servo on past the tolerance towards a tighter one (`aim`).

Only `chamfer_stop` is on by default: on development goals the misses at 0.1 were the
small-action stop with 10-15 mm still to go, and on fresh seeds the chamfer stop (with the
simulated arm's fine moves, `WorldConfig.fine_move_tolerance`) raised success at 0.1 while the
step shrink and the Jacobian blend did not help (docs/servoing.md, docs/performance.md).
`chamfer_stop=False` with the others off is the paper's loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np

from deformernet.config import FRACTION, Range
from deformernet.geometry import resample_cloud
from deformernet.geometry.neighbors import knn_indices

FEATURE_NEIGHBOURS = 8
"""Current points averaged per anchor in `ShapeFeature` (a 1024-point view has ~3 mm spacing
on a 10 cm object: 8 neighbours smooth the sampling without blurring the shape)."""


@dataclass
class FinePhaseConfig:
    """What the loop does once chamfer_paper < `switch` x its tolerance (all off by default)."""

    switch: Annotated[float, Range(ge=1, le=100)] = 2.0
    """The fine phase applies while chamfer_paper < switch x --servo.success-chamfer-paper
    (checked at every observation: above it again, the coarse rules apply again)."""
    jacobian_weight: Annotated[float, FRACTION] = 0.0
    """In the fine phase, the move is (1 - w) x the network's + w x a damped least-squares
    step on the Jacobian estimated from this episode's moves; 0: off, 1: the Jacobian alone."""
    jacobian_anchors: Annotated[int, Range(ge=4, le=4096)] = 32
    """Goal points (farthest-point sampled) at which the shape feature is read."""
    jacobian_damping: Annotated[float, Range(gt=0, le=100)] = 0.1
    """Damping of the least-squares step, relative to the mean of J^T J's eigenvalues: larger
    is shorter and safer along the directions the moves so far have barely excited."""
    jacobian_min_moves: Annotated[int, Range(ge=1, le=1000)] = 3
    """The Jacobian step is used once this many moves have updated it (3: every direction)."""
    jacobian_max_step: Annotated[float, Range(gt=0, le=1)] = 0.01
    """The Jacobian step is clipped per axis to this (m) before blending."""
    step_shrink: bool = False
    """In the fine phase, scale the move by chamfer_paper / (switch x tolerance), bounded below
    by --servo.fine.step-scale-min: 1 at the switch distance, 1/switch at the tolerance."""
    step_scale_min: Annotated[float, Range(gt=0, le=1)] = 0.3
    """The smallest factor --servo.fine.step-shrink applies."""
    chamfer_stop: bool = True
    """In the fine phase, stop on the chamfer achieved instead of the predicted move's size:
    moves below --servo.min-action are made (unless every axis is under
    --servo.fine.min-move), and the loop stops once chamfer_paper has not improved by
    --servo.fine.min-improvement for --servo.fine.patience steps."""
    patience: Annotated[int, Range(ge=1, le=10_000)] = 2
    """With chamfer_stop: steps without an improvement before the fine phase gives up."""
    min_improvement: Annotated[float, Range(ge=0, lt=1)] = 0.02
    """With chamfer_stop: an observation improves when chamfer_paper < (1 - this) x the best."""
    min_move: Annotated[float, Range(ge=0, le=1)] = 0.0005
    """With chamfer_stop: a move whose every axis is at most this (m) still stops the loop."""
    return_to_best: bool = False
    """When the loop stops for want of progress and its best observation was in the fine phase
    and not the last, move the tool back to where that observation was taken and observe once
    more (phase "return": one move, re-aimed from where it ends until the tool is within
    --servo.fine.min-move of that position, at most four); the episode's result is that last
    observation."""
    aim: Annotated[float, Range(gt=0, le=1)] = 1.0
    """Keep servoing past the tolerance until chamfer_paper < aim x --servo.success-chamfer-paper
    (1: stop at the first observation under the tolerance). Once under the tolerance, the first
    move that does not improve ends the loop, and when it took the shape back above the
    tolerance the tool returns to where the best shape was; success is the final observation
    under the tolerance either way."""

    @property
    def enabled(self) -> bool:
        """Whether any fine-phase option is on (else the loop is the coarse loop throughout)."""
        return (
            self.jacobian_weight > 0 or self.step_shrink or self.chamfer_stop or self.return_to_best
        )

    def active(self, chamfer: float, tolerance: float) -> bool:
        """Whether an observation at `chamfer` (chamfer_paper) is in the fine phase."""
        return self.enabled and chamfer < self.switch * tolerance

    def step_scale(self, chamfer: float, tolerance: float) -> float:
        """The factor `step_shrink` applies at `chamfer` (1 when it is off)."""
        if not self.step_shrink:
            return 1.0
        return float(np.clip(chamfer / (self.switch * tolerance), self.step_scale_min, 1.0))

    def improved(self, chamfer: float, best: float) -> bool:
        """The fine phase's test of progress (with chamfer_stop)."""
        return chamfer < best * (1.0 - self.min_improvement)


class ShapeFeature:
    """A low-dimensional shape feature for the Jacobian: the current cloud read at K fixed goal
    points, each as the mean of its `FEATURE_NEIGHBOURS` nearest current points (3K numbers).

    `error(cloud)` is the goal-minus-current displacement field at those points, zero at the
    goal. Chosen over the network's encoder feature because it exists for every policy (the
    oracle, baselines, plain callables), costs one KD-tree query of K x 8 points per
    observation (well under a millisecond against the network's forward pass), measures what
    chamfer_paper measures (goal -> current nearest neighbours), and is close to linear in the
    tool displacement for small moves (the points near the grasp move with the tool). Its
    blind spot: motion along the surface slides the neighbours with it and is barely seen.
    """

    def __init__(self, goal: np.ndarray, anchors: int) -> None:
        goal = np.asarray(goal, dtype=np.float64)
        self.anchors = resample_cloud(goal, min(int(anchors), len(goal))).astype(np.float64)
        self.target = self(goal)

    def __call__(self, cloud: np.ndarray) -> np.ndarray:
        pts = np.asarray(cloud, dtype=np.float64)
        k = min(FEATURE_NEIGHBOURS, len(pts))
        return pts[knn_indices(pts, self.anchors, k)].mean(axis=1).reshape(-1)

    def error(self, cloud: np.ndarray) -> np.ndarray:
        return self.target - self(cloud)


class BroydenJacobian:
    """Online estimate of J (rows x 3) with feature change ~ J @ tool displacement.

    Rank-one (Broyden) updates `J += (df - J dx) p^T / (p^T dx)` from each move made. Plain
    Broyden (p = dx) forgets the secants of the moves before; here p is dx with its component
    in the span of the last `cols - 1` moves removed (Gay and Schnabel's projected update), so
    the last three moves are all matched exactly: a linear map is recovered from any three
    independent moves. A move (nearly) in the span of the recent ones restarts the memory with
    a plain update. Moves under `min_norm` (m) are ignored (a feature change that small is
    mostly sampling noise).
    """

    def __init__(self, rows: int, cols: int = 3, min_norm: float = 1e-4) -> None:
        self.J = np.zeros((rows, cols))
        self.cols = cols
        self.min_norm = float(min_norm)
        self.updates = 0
        self._recent: list[np.ndarray] = []

    def update(self, dx: np.ndarray, df: np.ndarray) -> bool:
        """One secant (tool displacement `dx`, feature change `df`); False if ignored."""
        dx = np.asarray(dx, dtype=np.float64).reshape(-1)
        df = np.asarray(df, dtype=np.float64).reshape(-1)
        n = float(np.linalg.norm(dx))
        if not (n > self.min_norm and np.isfinite(df).all()):
            return False
        p = dx
        if self._recent:
            q, _ = np.linalg.qr(np.stack(self._recent, axis=1))
            p = dx - q @ (q.T @ dx)
            if np.linalg.norm(p) < 0.1 * n:  # (nearly) no new direction: restart the memory
                p, self._recent = dx, []
        self.J += np.outer(df - self.J @ dx, p) / float(p @ dx)
        self._recent = [*self._recent, dx][-(self.cols - 1) :] if self.cols > 1 else []
        self.updates += 1
        return True


def dls_step(J: np.ndarray, error: np.ndarray, damping: float) -> np.ndarray:
    """The damped least-squares move towards the goal feature: argmin |J dx - error|^2 +
    lam |dx|^2 with lam = damping x trace(J^T J) / cols (zero while J is zero)."""
    jtj = J.T @ J
    scale = float(np.trace(jtj)) / J.shape[1]
    if not scale > 0:
        return np.zeros(J.shape[1])
    return np.linalg.solve(jtj + damping * scale * np.eye(J.shape[1]), J.T @ error)
