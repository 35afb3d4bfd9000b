"""The training commands' configs, the single source of truth for their CLI flags: no torch.

`TrainConfig` (`deformernet train`), `KeypointTrainConfig` (`deformernet train-keypoints`),
`MPRegressorTrainConfig` (`deformernet train-mp-regressor`) and `MPPredictorTrainConfig`
(`deformernet train-mp-predictor`). Every trainer (`baselines.config.FpfhTrainConfig` too)
holds one `Schedule` (epochs, batches, Adam's learning rate and its decay, the validation split)
and one `Compute` (device, threads, progress bars), nested without a prefix so their flags read
`--epochs`, `--lr`, `--device`; each trainer's own defaults are its `default_factory`.
`LoopOptions` are the switches of the shared loop (`training.loop`) that only `deformernet
train` offers. They live apart from the training code so that `--help` and reading a run's
resolved config need no torch; `training.train`, `training.keypoints`, `training.mp_regressor`
and `training.mp_predictor` re-export them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from deformernet.config import (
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
from deformernet.models.config import DeformerNetConfig, KeypointConfig, MPPredictorConfig

ROTATION_WEIGHT = 48.0
"""The default weight of a pose head's geodesic term (per radian, against the translation MSE
in mm^2): the bimanual DeformerNet's. A 1-degree error then costs about as much as a 0.9 mm
error on each translation coordinate."""
ROTATION_WEIGHT_RANGE = Range(ge=0, le=1e6)
"""What `--rotation-weight` accepts (the CLI check and the config's own)."""


def check_at_least_one(**values: int | None) -> None:
    """Each given count (None: unset) must be >= 1; the error names the option."""
    for name, v in values.items():
        if v is not None and v < 1:
            raise ValueError(f"{name}: must be >= 1, got {v}")


def check_positive(**values: float) -> None:
    """Each given number must be positive and finite; the error names the option."""
    for name, v in values.items():
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"{name}: must be positive, got {v}")


@dataclass
class Schedule:
    """What every trainer fits for how long: Adam on batches for `epochs`, its learning rate
    multiplied by `lr_gamma` every `lr_step_epochs` (StepLR), on the share of the data that
    the seeded split does not hold out for validation."""

    epochs: Annotated[int, EPOCHS] = 150
    batch_size: Annotated[int, Range(ge=1, le=1_000_000)] = 32
    """samples per optimizer step, summed over all processes of a torchrun job"""
    lr: Annotated[float, LEARNING_RATE] = 1e-3
    lr_step_epochs: Annotated[int, Range(ge=1, le=1_000_000)] = 50
    """multiply the learning rate by `lr_gamma` every this many epochs"""
    lr_gamma: Annotated[float, Range(gt=0, le=1)] = 0.1
    val_fraction: Annotated[float, Range(ge=0, lt=1)] = 0.1
    """share of the data held out for validation (split with `seed`: by trajectory, or by
    (object, manipulation point) pair where the labels are per pair)"""
    seed: Annotated[int, SEED] = 0
    """split, initialisation and shuffling seed (the same seed gives every trainer the same
    split of a dataset)"""
    max_steps_per_epoch: Annotated[int | None, Range(ge=1, le=1_000_000_000)] = None
    """cap on optimizer steps per epoch (quick experiments); None = the whole training set"""

    def validate(self) -> None:
        """One-line errors naming the option."""
        check_at_least_one(
            epochs=self.epochs,
            batch_size=self.batch_size,
            lr_step_epochs=self.lr_step_epochs,
            max_steps_per_epoch=self.max_steps_per_epoch,
        )
        check_positive(lr=self.lr, lr_gamma=self.lr_gamma)
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction: must be in [0, 1), got {self.val_fraction}")


@dataclass
class Compute:
    """Where a trainer runs and what it shows (changes nothing it learns)."""

    device: str = "cpu"
    """`cpu`, `cuda` or `cuda:N`; under torchrun `cuda` means each process's local GPU"""
    threads: Annotated[int | None, THREADS] = None
    """torch CPU threads per process; default: torch's choice (under torchrun: the cores
    divided among the local processes)"""
    progress: bool = True
    """tqdm progress bars (rank 0 only)"""


@dataclass
class LoopOptions:
    """Switches of the shared training loop (`training.loop`) that `deformernet train` offers;
    the other trainers run the loop with these defaults."""

    weight_decay: Annotated[float, Range(ge=0, le=10)] = 0.0
    bf16: bool = False
    """bfloat16 autocast for the forward pass (CPU or GPU); on a CPU without native bf16
    (AVX512-BF16/AMX, see `lscpu`) it is emulated, slower than fp32, and the run warns so"""
    compile: bool = False
    """torch.compile (inductor) the encoder layers: faster steps after a one-off compile of
    about a minute per input shape on 2 cores; without a C++ compiler it warns and runs eagerly"""
    micro_batch: Annotated[int | None, Range(ge=1, le=1_000_000)] = None
    """pairs per forward/backward chunk (gradients are accumulated, so the update is the same);
    default: 8 on the CPU (measured fastest of 2/4/8/16/32 there, and it bounds activation
    memory); the whole per-process batch on a GPU"""
    num_workers: Annotated[int, Range(ge=0, le=1024)] = 0
    """DataLoader worker processes (geometry is precomputed, so 0 is usually fastest)"""
    precompute_geometry: bool = False
    """compute every cloud's FPS/kNN/density once before training (else: lazily, cached)"""
    pairs_per_goal: Annotated[int, Range(ge=1, le=1_000_000)] = 1
    """batches made of runs of up to this many pairs that share a goal cloud (one trajectory's
    checkpoints), each shared goal encoded once per chunk: fewer encoder passes per pair, at
    the cost of less independent pairs in a batch (docs/performance.md); 1: pairs shuffled freely"""
    resume: bool = False
    """continue the run in `out` from its last checkpoint (model, optimizer, scheduler, epoch)"""
    tensorboard: bool = False
    tune_malloc: bool = False
    """keep freed activation buffers in glibc's heap (mallopt) instead of unmapping them:
    each step would otherwise page-fault its large buffers in again"""

    def validate(self, batch_size: int) -> None:
        """One-line errors naming the option (`pairs_per_goal` runs fill a batch)."""
        check_at_least_one(micro_batch=self.micro_batch)
        ppg = self.pairs_per_goal
        if isinstance(ppg, bool) or not isinstance(ppg, int) or not 1 <= ppg <= batch_size:
            raise ValueError(
                f"pairs_per_goal: must be a whole number from 1 to batch_size, got {ppg!r}"
            )


ScheduleArgs = tyro.conf.OmitArgPrefixes[Schedule]
"""A trainer's `schedule` field: its options read `--epochs`, `--lr`, ..."""
ComputeArgs = tyro.conf.OmitArgPrefixes[Compute]
"""A trainer's `compute` field: `--device`, `--threads`, `--progress`."""
LoopArgs = tyro.conf.OmitArgPrefixes[LoopOptions]
"""`TrainConfig.loop`: `--bf16`, `--micro-batch`, `--resume`, ..."""


@dataclass
class TrainConfig:
    """Train DeformerNet on (current cloud, goal cloud) -> tool displacement pairs.

    Defaults follow the original: MSE on displacements in millimetres, Adam, lr 1e-3 decayed
    x0.1 every 50 epochs, batch 32, xavier-normal init. The original trained 240-360 epochs.
    """

    data: str
    """dataset folder (see deformernet.data), or `synthetic:N` for N generated smoke-test pairs"""
    out: Annotated[Path, OUT_DIR]
    """run folder: checkpoints (best/, last/), metrics.csv, tensorboard/, resolved_config.json"""
    schedule: ScheduleArgs = field(default_factory=Schedule)
    label_scale: Annotated[float, POSITIVE] = 1000.0
    """labels (metres) are multiplied by this for the loss: 1000 trains in millimetres"""
    model: DeformerNetConfig = field(default_factory=DeformerNetConfig)
    compute: ComputeArgs = field(default_factory=Compute)
    loop: LoopArgs = field(
        default_factory=lambda: LoopOptions(
            precompute_geometry=True, tensorboard=True, tune_malloc=True
        )
    )
    init: str | None = None
    """start from this checkpoint's weights (fine-tuning: a new optimizer and schedule); a run
    folder, its best/ or last/, or `shipped:box_5kpa`; the architecture comes from it, except
    that a one-arm translation model given to a pose head (`--model.arms 2` and/or
    `--model.rotation`) lends it its encoder and hidden layers, each arm's translation outputs
    starting as a copy of its own (`DeformerNet.widened_from`)"""
    pairing: Literal["final", "later"] = "final"
    """final: each checkpoint of a trajectory paired with its final one (the paper's); later:
    with every later checkpoint of its own trajectory (about twice the pairs from the same
    data; the split stays by trajectory)"""
    rotation_weight: Annotated[float, ROTATION_WEIGHT_RANGE] = ROTATION_WEIGHT
    """a rotation head's loss: the translation MSE (mm^2) plus this x each arm's mean geodesic
    angle (rad); also weighs `val_pose_loss`, which picks best/. No effect on other heads"""

    def __post_init__(self) -> None:
        w = self.rotation_weight
        if not ROTATION_WEIGHT_RANGE.accepts(w):
            raise ValueError(
                f"rotation_weight: a number {ROTATION_WEIGHT_RANGE.describe()}, got {w!r}"
            )
        self.schedule.validate()
        self.loop.validate(self.schedule.batch_size)
        check_positive(label_scale=self.label_scale)
        if self.init is not None and self.loop.resume:
            raise ValueError("init and resume exclude each other: resume continues its own run")


@dataclass
class KeypointTrainConfig:
    """Train the unsupervised keypoint (Transporter) network on organized-cloud pairs."""

    data: Path
    """dataset folder written by `deformernet generate` (with organized clouds)"""
    out: Annotated[Path, OUT_DIR]
    """run folder: best/, last/, metrics.csv, resolved_config.json"""
    model: KeypointConfig = field(default_factory=KeypointConfig)
    """architecture; `center`/`scale` are replaced by statistics of the training images"""
    schedule: ScheduleArgs = field(
        default_factory=lambda: Schedule(epochs=30, batch_size=16, lr_step_epochs=20)
    )
    swap: Annotated[float, FRACTION] = 0.5
    """probability of swapping source and target of a training pair"""
    compute: ComputeArgs = field(default_factory=Compute)
    max_val_pairs: Annotated[int | None, COUNT] = 512
    """validation uses at most this many pairs (evenly spaced; None = all)"""
    normalisation_images: Annotated[int, COUNT] = 256
    """training images used for the xyz normalisation statistics"""
    fixed_fraction: Annotated[float, FRACTION] = 0.25
    """for the validation grasp error: the share of the initial cloud's y extent at the fixed
    (-y) end that is not graspable (the data's `grasp_free_fraction`)"""
    max_val_goals: Annotated[int, Range(ge=0, le=1_000_000_000)] = 64
    """validation (initial, goal) views on which the heuristic's grasp error is measured"""
    correspondence_weight: Annotated[float, Range(ge=0, le=1e6)] = 0.0
    """weight of the material-correspondence term (needs data generated with --material);
    0: the plain Transporter loss"""
    init: str | None = None
    """fine-tune from this keypoint run or model folder (its architecture and normalisation)"""

    def __post_init__(self) -> None:
        self.schedule.validate()
        check_at_least_one(max_val_pairs=self.max_val_pairs)
        if not 0.0 <= self.swap <= 1.0:
            raise ValueError(f"swap: must be in [0, 1], got {self.swap}")
        if not (self.correspondence_weight >= 0 and math.isfinite(self.correspondence_weight)):
            raise ValueError(
                f"correspondence_weight: must be finite and >= 0, got {self.correspondence_weight}"
            )


@dataclass
class MPRegressorTrainConfig:
    """Train the manipulation-point regressor on (initial cloud, goal cloud) -> point."""

    data: Path
    """dataset folder written by `deformernet generate`"""
    out: Annotated[Path, OUT_DIR]
    """run folder: best/, last/, metrics.csv, resolved_config.json"""
    goals: Literal["all", "final"] = "all"
    """goal clouds: every later checkpoint of the pair, or only trajectory-final shapes"""
    model: DeformerNetConfig = field(default_factory=DeformerNetConfig)
    init: str | None = None
    """start from these DeformerNet weights (a run folder, its best/ or last/, or
    `shipped:box_5kpa`), whose encoder already responds to deformation (the shipped regressor
    was fine-tuned from the box model); the architecture comes from it"""
    schedule: ScheduleArgs = field(default_factory=lambda: Schedule(epochs=60, lr_step_epochs=25))
    label_scale: Annotated[float, POSITIVE] = 1000.0
    """metres -> loss units (1000: millimetres)"""
    compute: ComputeArgs = field(default_factory=Compute)
    max_val_examples: Annotated[int | None, COUNT] = 512

    def __post_init__(self) -> None:
        self.schedule.validate()
        check_at_least_one(max_val_examples=self.max_val_examples)
        check_positive(label_scale=self.label_scale)
        if self.model.out_dim != 3:
            raise ValueError("model.out_dim: the regressor outputs a 3D point (out_dim 3)")


@dataclass
class MPPredictorTrainConfig:
    """Train the dense manipulation-point predictor: a score per initial point, given the goal."""

    data: tuple[Path, ...]
    """dataset folder(s) written by `deformernet generate` (the regressor's examples); several
    are read as one, each split by pair with the same seed"""
    out: Annotated[Path, OUT_DIR]
    """run folder: best/, last/, metrics.csv, resolved_config.json"""
    goals: Literal["all", "final"] = "all"
    """goal clouds: every later checkpoint of the pair, or only trajectory-final shapes"""
    model: MPPredictorConfig = field(default_factory=MPPredictorConfig)
    init: str | None = None
    """start from these weights (a run folder, its best/ or last/, or `shipped:<name>`): a
    DeformerNet gives the encoder (its architecture is adopted), a predictor the whole model
    (fine-tuning, its architecture is adopted)"""
    sigma: Annotated[float, Range(gt=0, le=10)] = 0.01
    """width (m) of the soft target: softmax over the points of -d^2 / (2 sigma^2), d the
    distance to the labelled manipulation point"""
    schedule: ScheduleArgs = field(
        default_factory=lambda: Schedule(epochs=60, batch_size=16, lr_step_epochs=25)
    )
    compute: ComputeArgs = field(default_factory=Compute)
    max_val_examples: Annotated[int | None, COUNT] = 512

    def __post_init__(self) -> None:
        if isinstance(self.data, (str, Path)):
            self.data = (Path(self.data),)
        self.data = tuple(Path(d) for d in self.data)
        if not self.data:
            raise ValueError("data: give at least one dataset folder")
        self.schedule.validate()
        check_at_least_one(max_val_examples=self.max_val_examples)
        if not (self.sigma > 0 and math.isfinite(self.sigma)):
            raise ValueError(f"sigma: must be a positive length in metres, got {self.sigma}")


__all__ = [
    "Compute",
    "ComputeArgs",
    "KeypointTrainConfig",
    "LoopOptions",
    "MPPredictorTrainConfig",
    "MPRegressorTrainConfig",
    "ROTATION_WEIGHT",
    "Schedule",
    "ScheduleArgs",
    "TrainConfig",
]
