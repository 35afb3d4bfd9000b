"""The baselines' configs, apart from their code: no torch, open3d or scipy import.

`FpfhTrainConfig` (`deformernet train-fpfh`) with the `DescriptorConfig` it holds,
`TrainRLConfig` (`deformernet train-rl`) with `PPOConfig`, `ActorCriticConfig` and the
`BaselineTask` every baseline shares. Model folders store `FpfhModelConfig` (with its
`DescriptorConfig`) and `ActorCriticConfig` by field. This module is all that those commands'
`--help` loads; `baselines.fpfh`, `baselines.rl` and `baselines.task` re-export its names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from deformernet.config import (
    COORDINATE,
    COUNT,
    EPOCHS,
    FRACTION,
    LEARNING_RATE,
    OUT_DIR,
    POSITIVE,
    SEED,
    THREADS,
    Range,
)
from deformernet.models.config import EncoderConfig
from deformernet.sim.objects import ObjectChoice
from deformernet.training.config import Compute, ComputeArgs, Schedule, ScheduleArgs

FPFH_BINS = 33
"""Bins of one point's FPFH: three 11-bin sub-histograms (open3d)."""


@dataclass
class BaselineTask(ObjectChoice):
    """Which object and grasp the baselines share: the object block (`--task.shape`,
    `--task.stiffness`, `--task.inside`, `--task.target-vertices`, `--object` ...) and the
    seed that draws the object and its manipulation point."""

    stiffness: Annotated[int, tyro.conf.arg(aliases=("--task.stiffness-kpa",))] = 5
    """Stiffness class in kPa: 1, 5 or 10."""
    object_seed: Annotated[int, SEED] = 2022
    """the object and its manipulation point come from this seed (not a training-data seed)"""


@dataclass(frozen=True)
class DescriptorConfig:
    """How the per-point FPFH is computed and aggregated into one vector per cloud.

    Radii suit the ~4-5 mm point spacing of a 1024-point partial view of a box (open3d's usual
    rule of thumb: normals at ~2x, features at ~5x the spacing).
    """

    normal_radius: Annotated[float, POSITIVE] = 0.01
    normal_max_nn: Annotated[int, COUNT] = 30
    feature_radius: Annotated[float, POSITIVE] = 0.025
    feature_max_nn: Annotated[int, COUNT] = 100
    value_bins: Annotated[int, Range(ge=1, le=1000)] = 5
    """per FPFH bin, a histogram of its value over the points with this many bins"""
    viewpoint: Annotated[tuple[float, float, float], COORDINATE] = (0.24, -0.27, 0.27)
    """normals are turned towards this point (the simulated camera's position by default)"""
    num_points: Annotated[int, Range(ge=8, le=1_000_000)] = 1024
    """larger clouds are FPS-resampled to this first (FPFH depends on density)"""

    @property
    def dim(self) -> int:
        return FPFH_BINS * (1 + self.value_bins)


@dataclass(frozen=True)
class FpfhModelConfig:
    """Architecture of a trained FPFH baseline (config.json's `architecture`)."""

    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    pca_dim: Annotated[int, COUNT] = 30
    """PCA dimensions the descriptor is projected to"""
    hidden: Annotated[tuple[int, ...], COUNT] = (128, 64)
    """hidden widths of the MLP on the PCA-feature difference"""
    label_scale: Annotated[float, POSITIVE] = 1000.0
    """MLP outputs per metre of displacement (1000: millimetres)"""


@dataclass
class FpfhTrainConfig:
    """Train the Hu et al. 2019 FPFH baseline on a DeformerNet dataset (same pairs and split)."""

    data: str
    """dataset folder written by `deformernet generate` (the one DeformerNet trained on), or
    `synthetic:N` for N generated smoke-test pairs (as `deformernet train`)"""
    out: Annotated[Path, OUT_DIR]
    """run folder: best/ (the model), metrics.json, resolved_config.json"""
    schedule: ScheduleArgs = field(default_factory=lambda: Schedule(batch_size=64))
    """the split matches `deformernet train` with the same seed and validation share"""
    pca_dim: Annotated[int, COUNT] = 30
    hidden: Annotated[tuple[int, ...], COUNT] = (128, 64)
    label_scale: Annotated[float, POSITIVE] = 1000.0
    """labels (metres) times this for the loss: millimetres, as DeformerNet"""
    max_pairs: Annotated[int | None, COUNT] = None
    """use only the first N training pairs (quick runs); None = all"""
    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    compute: ComputeArgs = field(default_factory=lambda: Compute(threads=1))


def small_encoder() -> EncoderConfig:
    """A small DeformerNet encoder (256 points, widths 32/64/128): ~0.37 M parameters per net."""
    return EncoderConfig(
        num_points=256, npoints=(128, 32), nsamples=(16, 16), mlps=((32,), (64,), (128,))
    )


@dataclass(frozen=True)
class ActorCriticConfig:
    encoder: EncoderConfig = field(default_factory=small_encoder)
    head: Annotated[tuple[int, ...], COUNT] = (64, 32)
    shared_encoder: bool = False
    """one encoder for actor and critic (half the compute) instead of two separate nets"""
    init_log_std: Annotated[float, Range(ge=-20, le=5)] = -0.7
    """initial log std of the Gaussian policy, in [-1, 1] action units"""


@dataclass
class PPOConfig:
    total_steps: Annotated[int, COUNT] = 400
    """environment steps to train for (relabelled copies do not count: they cost no simulation)"""
    steps_per_update: Annotated[int, COUNT] = 200
    epochs: Annotated[int, EPOCHS] = 4
    minibatch: Annotated[int, COUNT] = 64
    lr: Annotated[float, LEARNING_RATE] = 3e-4
    gamma: Annotated[float, FRACTION] = 0.99
    gae_lambda: Annotated[float, FRACTION] = 0.95
    clip: Annotated[float, Range(gt=0, le=10)] = 0.2
    value_coef: Annotated[float, Range(ge=0, le=1e6)] = 0.5
    entropy_coef: Annotated[float, Range(ge=0, le=1e6)] = 1e-3
    max_grad_norm: Annotated[float, POSITIVE] = 0.5
    her_copies: Annotated[int, Range(ge=0, le=1000)] = 1
    """hindsight copies added per episode (0 = plain PPO)"""
    success_chamfer_paper: Annotated[float, Range(gt=0, le=10)] = 0.2
    """threshold for relabelled terminations (the env's own for real episodes)"""
    seed: Annotated[int, SEED] = 0


@dataclass
class TrainRLConfig:
    """Train the PPO + hindsight-relabelling baseline (docs/baselines.md)."""

    out: Annotated[Path, OUT_DIR]
    """run folder: last/ (the model, its Adam moments and learning curve), metrics.json,
    resolved_config.json"""
    env: Literal["task", "shape-servo"] = "task"
    """task: the baselines' fixed box and grasp, new goal each episode; shape-servo: the
    registered deformernet/ShapeServo-v0 (a new object every episode)"""
    task: BaselineTask = field(default_factory=BaselineTask)
    episode_steps: Annotated[int, COUNT] = 20
    max_action: Annotated[float, Range(gt=0, le=1)] = 0.02
    """per-axis action limit (m)"""
    reference_data: Path | None = None
    """if given, train for `multiplier` x the training pairs DeformerNet gets from this dataset
    (its default split: validation 0.1, seed 0); overrides --ppo.total-steps"""
    multiplier: Annotated[float, POSITIVE] = 10.0
    ppo: PPOConfig = field(default_factory=PPOConfig)
    model: ActorCriticConfig = field(default_factory=ActorCriticConfig)
    threads: Annotated[int, THREADS] = 1
    resume: bool = False
    """continue the run in --out from its last update: the same weights, Adam moments and
    learning curve, and the same next update as if it had never stopped; a larger
    --ppo.total-steps extends it"""
    time_budget_h: Annotated[float | None, POSITIVE] = None
    """start no update after this many hours of this run (it saves after every update and
    resumes later with --resume)"""
    progress: bool = True


__all__ = [
    "ActorCriticConfig",
    "BaselineTask",
    "DescriptorConfig",
    "FPFH_BINS",
    "FpfhTrainConfig",
    "PPOConfig",
    "TrainRLConfig",
    "small_encoder",
]
