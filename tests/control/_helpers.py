"""Synthetic clouds, tiny models, one-batch training options and the smallest `evaluate mp`
config, shared by the grasp-selection, keypoint and dense-predictor tests; a policy's first step
beside its model's raw output, shared by the pose and two-arm servo tests."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from deformernet.models.config import DeformerNetConfig, EncoderConfig
from deformernet.models.deformernet import ArmMotion, MPRegressor

if TYPE_CHECKING:
    from deformernet.evaluation.config import MPEvalConfig
    from deformernet.sim.world import SimWorld

FREE_Y = 0.03  # the synthetic box bends up beyond this y
TINY_ENCODER = EncoderConfig(
    num_points=128, npoints=(64, 16), nsamples=(8, 8), mlps=((16,), (16,), (32,))
)


def box(rng: np.random.Generator, lift: float = 0.0, n: int = 6000) -> np.ndarray:
    """Dense top + front face of a box fixed at y = -0.07; beyond y = FREE_Y it bends up."""
    top = np.column_stack(
        [rng.uniform(-0.04, 0.04, n), rng.uniform(-0.07, 0.07, n), np.full(n, 0.035)]
    )
    front = np.column_stack(
        [
            rng.uniform(-0.04, 0.04, n // 3),
            np.full(n // 3, -0.07),
            rng.uniform(0.005, 0.035, n // 3),
        ]
    )
    pts = np.concatenate([top, front])
    pts[:, 2] += lift * np.clip((pts[:, 1] - FREE_Y) / (0.07 - FREE_Y), 0, 1)
    return pts


def tiny_regressor(tmp_path: Path, seed: int = 0) -> Path:
    """An untrained regressor on TINY_ENCODER, saved under tmp_path/reg."""
    torch.manual_seed(seed)
    model = MPRegressor(DeformerNetConfig(encoder=TINY_ENCODER, head=(16,)))
    return model.save_pretrained(tmp_path / "reg", {"labels": {"scale_from_metres": 1000.0}})


def one_batch_train_args(data: Path, out: Path) -> list[str]:
    """A training command's options for one epoch of one batch of 4, half the pairs held out,
    no progress bars."""
    one_batch = ["--epochs", "1", "--batch-size", "4", "--max-steps-per-epoch", "1"]
    held_out = ["--val-fraction", "0.5", "--no-progress"]
    return ["--data", str(data), "--out", str(out), *one_batch, *held_out]


def tiny_mp_eval_config(tmp_path: Path, max_steps: int, **kw: Any) -> MPEvalConfig:
    """`evaluate mp` at its smallest: one 150-vertex object, one goal, the oracle policy and no
    progress bars, into tmp_path/ev; `kw` sets more of the config's fields."""
    from deformernet.control.servo import ServoConfig
    from deformernet.evaluation.config import MPEvalConfig
    from deformernet.sim.objects import ObjectChoice

    return MPEvalConfig(
        out=tmp_path / "ev",
        objects=1,
        goals_per_object=1,
        object=ObjectChoice(target_vertices=150),
        oracle_policy=True,
        servo=ServoConfig(max_steps=max_steps),
        progress=False,
        **kw,
    )


def first_step_and_raw(
    world: SimWorld, goal: Any, policy: Any, model: torch.nn.Module
) -> tuple[Any, ArmMotion]:
    """From `goal`'s start state: `policy`'s step on the observed and goal clouds, and `model`'s
    split output for the same clouds as the policy prepares them (before the policy's clip)."""
    world.set_state(goal.start_state)
    start = world.observe().cloud
    step = policy(start, goal.cloud)
    with torch.no_grad():
        out = model(policy._prepare(start, "current"), policy._prepare(goal.cloud, "goal"))
        return step, model.split_output(out)
