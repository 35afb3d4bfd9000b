"""The grasp-choice block shared by every command that grasps an object (torch-free).

One dataclass, nested without a prefix (`GraspArgs`), so `--mp-method`, `--mp-predictor`,
`--mp-regressor`, `--keypoint-checkpoint` and `--mp-top-m` mean the same in `demo`, `servo`,
`evaluate generalization` and `evaluate mp`. `control.manipulation_point.resolve_grasp` turns
it into a selector.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from deformernet.config import COUNT, option_checks

MPMethod = Literal["auto", "oracle", "keypoint", "regression", "predictor", "random"]


@option_checks(
    mp_top_m=COUNT,
)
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
    mp_top_m: int | None = None
    """Keypoints the keypoint heuristic averages (default 5 % of K, at least 3)."""


@dataclass
class GraspChoice(GraspModels):
    """Where the tool grasps, chosen from the initial and goal clouds alone."""

    mp_method: MPMethod = "auto"
    """auto (default): a model given above (predictor, keypoint, regressor), else the type's own
    shipped one, else the shipped generalist dense predictor; never the oracle. oracle: the
    point that generated the goal, a simulator-only label used only when named. Every result
    row records the method that chose its grasp."""


GraspArgs = tyro.conf.OmitArgPrefixes[GraspChoice]
"""`GraspChoice` nested in a command's config with its flags unprefixed (`--mp-method`)."""
GraspModelArgs = tyro.conf.OmitArgPrefixes[GraspModels]
"""`GraspModels` nested unprefixed (`evaluate mp` compares methods, so it has no --mp-method)."""

__all__ = ["GraspArgs", "GraspChoice", "GraspModelArgs", "GraspModels", "MPMethod"]
