"""The smallest `evaluate generalization` config, shared by the evaluation and grasp-selection
tests."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from deformernet.control.config import GraspChoice
from deformernet.control.servo import ServoConfig
from deformernet.evaluation.generalization import GeneralizationConfig


def tiny_generalization_config(out: Path, max_steps: int, **kw: Any) -> GeneralizationConfig:
    """`evaluate generalization` at its smallest: one 150-vertex object from inside the training
    range, one goal, the oracle grasp, `max_steps` servo steps and no progress bar, into `out`;
    `kw` replaces or adds config fields."""
    base: dict[str, Any] = {
        "objects_inside": 1,
        "objects_outside": 0,
        "goals_per_object": 1,
        "target_vertices": 150,
        "grasp": GraspChoice(mp_method="oracle"),
        "servo": ServoConfig(max_steps=max_steps),
        "progress": False,
    }
    return GeneralizationConfig(out=out, **{**base, **kw})
