"""The grasp-choice block shared by every command that grasps an object (torch-free).

One dataclass, nested without a prefix (`GraspArgs`), so `--mp-method`, `--mp-predictor`,
`--mp-regressor`, `--keypoint-checkpoint` and `--mp-top-m` mean the same in `demo`, `servo`,
`evaluate generalization` and `evaluate mp`. `control.manipulation_point.resolve_grasp` turns
it into a selector. `Regrasp` is the block of what follows a miss.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from deformernet.config import COUNT, Range, check_options

MPMethod = Literal["auto", "oracle", "keypoint", "regression", "predictor", "random"]


@dataclass
class GraspModels:
    """The manipulation-point models a command may use; None: the one shipped for the type."""

    keypoint_checkpoint: Path | None = None
    """Keypoint model (`deformernet train-keypoints` run) for the keypoint method."""
    mp_regressor: Path | None = None
    """Manipulation-point regressor (`deformernet train-mp-regressor` run) for regression."""
    mp_predictor: Path | None = None
    """Dense predictor (`deformernet train-mp-predictor` run) for predictor; default: the type's
    own shipped predictor, else the shipped generalist one (every object type)."""
    mp_top_m: Annotated[int | None, COUNT] = None
    """Keypoints the keypoint heuristic averages (default 5 % of K, at least 3)."""


@dataclass
class GraspChoice(GraspModels):
    """Where the tool grasps, chosen from the initial and goal clouds alone."""

    mp_method: MPMethod = "auto"
    """auto (default): a model given above (predictor, keypoint, regressor), else the type's own
    shipped one, else the shipped generalist dense predictor; never the oracle. oracle: the
    point that generated the goal, a simulator-only label used only when named. Every result
    row records the method that chose its grasp."""


DEFAULT_PAIR_METHOD = "pair-alternate"
"""What `auto` means for a two-arm pair, in every command (a `control.pair_selection` name):
`pair-coverage`'s first pair, then re-grasps alternating with `pair-joint`; chosen by its
results on fresh goal seeds (docs/performance.md)."""
DEFAULT_PAIR_ORDER = "wider-gap"
"""Which arm takes which point of a two-arm pair by default (`evaluation.episodes.arm_order`):
the assignment that keeps the instruments farther apart."""
REGRASP_RADIUS_MM = 12.0
"""How far (mm) a re-grasp keeps from every point tried before: a little over the predictor's
training target width (sigma 10 mm), below the spacing of a large thin box's graspable vertices
(15-16 mm), so that a grasp one vertex off can be followed by its neighbour; 25 mm excluded the
neighbours and missed such boxes (docs/servoing.md)."""


@dataclass
class Regrasp:
    """What happens after a miss: let go and grasp elsewhere (`demo`, `evaluate
    generalization`). Only the grasp methods that rank points (predictor, random) re-grasp."""

    regrasps: Annotated[int, Range(ge=0, le=1000)] = 3
    """After a miss, let go and grasp the method's next-best point at least
    --regrasp-radius-mm from those tried, up to this many times; the episode's result is its
    last attempt (see --return-to-best). 0: one grasp per goal (the paper's protocol). Three:
    on development seeds a third and fourth grasp saved large outside objects seen from unusual
    poses that one re-grasp did not (docs/manipulation_point.md)."""
    regrasp_radius_mm: Annotated[float, Range(gt=0, le=10_000)] = REGRASP_RADIUS_MM
    """No re-grasp lands within this distance of a point tried before (see
    `REGRASP_RADIUS_MM`)."""
    regrasp_above: Annotated[float, Range(ge=1, le=100)] = 1.0
    """Re-grasp only after an attempt that ended at or above this multiple of the loop's
    tolerance (1: after every miss); an attempt that ended closer is kept."""
    return_to_best: bool = True
    """When the last attempt missed and an earlier one ended closer, grasp that attempt's point
    again and servo from it: the episode ends at the best grasp found, not the last one tried
    (one more attempt, only then)."""

    def validate(self) -> None:
        """The declared option checks above, for a block built in code too (the CLI applies
        them when it parses): one line naming the option."""
        n = self.regrasps
        if isinstance(n, bool) or not isinstance(n, int):
            raise ValueError(f"--regrasps: must be a whole number, got {n!r}")
        check_options(self)


GraspArgs = tyro.conf.OmitArgPrefixes[GraspChoice]
"""`GraspChoice` nested in a command's config with its flags unprefixed (`--mp-method`)."""
GraspModelArgs = tyro.conf.OmitArgPrefixes[GraspModels]
"""`GraspModels` nested unprefixed (`evaluate mp` compares methods, so it has no --mp-method)."""
RegraspArgs = tyro.conf.OmitArgPrefixes[Regrasp]
"""`Regrasp` nested unprefixed (`--regrasps`, `--regrasp-radius-mm`, `--regrasp-above`,
`--return-to-best`)."""

__all__ = [
    "DEFAULT_PAIR_METHOD",
    "DEFAULT_PAIR_ORDER",
    "REGRASP_RADIUS_MM",
    "GraspArgs",
    "GraspChoice",
    "GraspModelArgs",
    "GraspModels",
    "MPMethod",
    "Regrasp",
    "RegraspArgs",
]
