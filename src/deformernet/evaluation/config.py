"""The evaluation commands' configs, apart from the code that runs them: no torch import.

`ModelErrorConfig` (`deformernet evaluate model`), `MPEvalConfig` (`deformernet evaluate mp`) and
`SelectMPConfig` (`deformernet select-mp`) are the commands' CLI flags, so `--help` needs none
of torch, open3d or matplotlib. `evaluation.model_error` and `evaluation.manipulation_point`
re-export them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

from deformernet.config import (
    COORDINATE,
    COUNT,
    OUT_DIR,
    OUT_FILE,
    SEED,
    Range,
    Scale,
)
from deformernet.control.config import REGRASP_RADIUS_MM, GraspModelArgs, GraspModels
from deformernet.control.servo import ServoConfig
from deformernet.sim.objects import ObjectChoice, ObjectChoiceArgs, ObjectType, ObjectTypeArgs
from deformernet.sim.world import WorldConfig


@dataclass
class ModelErrorConfig:
    """Displacement error (mm) of a DeformerNet checkpoint on every pair of a dataset."""

    data: Path
    """a dataset folder from `deformernet generate` (all of its pairs are used)"""
    checkpoint: Path | None = None
    """checkpoint folder; default: the shipped model for --shape/--stiffness"""
    object: ObjectTypeArgs = field(default_factory=ObjectType)
    split: Literal["all", "val"] = "all"
    """all: every pair (a held-out dataset); val: only the trajectories of the checkpoint's own
    validation split (the dataset it trained on, or a regeneration of its first pairs with the
    same seed: generation is a pure function of the seed and the pair index)"""
    out: Annotated[Path | None, OUT_DIR] = None
    """folder for model_error.json and the resolved config; default: print only"""
    batch_size: Annotated[int, Range(ge=1, le=1_000_000)] = 32


SCALES: dict[Scale, tuple[int, int]] = {"default": (2, 2), "paper": (10, 10)}
"""(objects, goals per object)."""


@dataclass
class MPEvalConfig:
    """Compare grasp selection methods: servo from each method's grasp to the same goals."""

    object: ObjectChoiceArgs = field(default_factory=ObjectChoice)
    """The objects: the `--shape` type (or `--object`), drawn `--inside` or outside its ranges."""
    checkpoint: Path | None = None
    """DeformerNet policy (`deformernet train` run); default: the shipped model."""
    oracle_policy: bool = False
    """Instead of DeformerNet, a scripted policy that moves the tool by the goal's own tool
    displacement from wherever it grasped (ignores the clouds): isolates the grasp's effect."""
    oracle_max_step: Annotated[float, Range(gt=0, le=1)] = 0.03
    """Per-axis step (m) of the scripted policy."""
    grasp: GraspModelArgs = field(default_factory=GraspModels)
    """The models of the keypoint, regression and predictor methods (default: shipped)."""
    methods: (
        tuple[Literal["oracle", "keypoint", "regression", "predictor", "random"], ...] | None
    ) = None
    """Methods to compare (oracle keypoint regression predictor random); default: every method
    that has a model (the given or shipped one); the results say which were left out and why."""
    out: Annotated[Path, OUT_DIR] = Path("eval_mp")
    scale: Scale = "default"
    """default: 2 objects x 2 goals; paper: 10 x 10."""
    objects: Annotated[int | None, COUNT] = None
    goals_per_object: Annotated[int | None, COUNT] = None
    seed: Annotated[int, SEED] = 424242
    servo: ServoConfig = field(default_factory=ServoConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    progress: bool = True


@dataclass
class SelectMPConfig:
    """Choose where to grasp from an initial and a goal cloud file; print JSON, draw a PNG."""

    initial: Path
    """Initial (un-deformed) object cloud file (.ply .pcd .npz .bag ...), world frame."""
    goal: Path
    """Goal cloud file, same frame."""
    checkpoint: Path | None = None
    """Keypoint model (train-keypoints run), with --method regression a train-mp-regressor run,
    with --method predictor a train-mp-predictor run; default: the model of that method shipped
    for --shape/--stiffness (the predictor: the generalist one, for every object type)."""
    method: Literal["keypoint", "regression", "predictor"] = "predictor"
    """predictor: the dense manipulation-point predictor (default); regression; keypoint."""
    fixed_side: str | None = None
    """Region of the initial cloud that must not be grasped: 'y<-0.05', 'x>0.1' (metres) or
    'ymin:25%' (that share of the extent at the low end of y); comma-separated for several."""
    exclude: Annotated[tuple[float, ...], COORDINATE] = ()
    """Points already tried (x y z in metres, several one after another): after a miss, the
    predictor's next-best point at least --exclude-radius-mm from each (the re-grasp of
    `evaluate generalization --regrasps`). Only the predictor ranks points."""
    exclude_radius_mm: Annotated[float, Range(ge=0, le=10_000)] = REGRASP_RADIUS_MM
    """The next point lies at least this far from each --exclude point (as `evaluate
    generalization --regrasp-radius-mm`)."""
    object: ObjectTypeArgs = field(default_factory=ObjectType)
    """The type whose shipped model is used when --checkpoint is not given."""
    top_m: Annotated[int | None, COUNT] = None
    picture: Annotated[Path | None, OUT_FILE] = Path("select_mp.png")
    """PNG of both clouds, the keypoints, their displacements and the chosen point (None: none)."""
    camera_position: Annotated[tuple[float, float, float] | None, COORDINATE] = None
    """Camera used to organize the clouds for the keypoint model (default: the training camera
    recorded in the checkpoint)."""
    camera_target: Annotated[tuple[float, float, float] | None, COORDINATE] = None
    camera_fovy: Annotated[float | None, Range(gt=0, lt=180)] = None
    topic: str | None = None
    """PointCloud2 topic when a file is a ROS bag."""
    index: Annotated[int, Range(ge=-1_000_000_000, le=1_000_000_000)] = 0


__all__ = ["MPEvalConfig", "ModelErrorConfig", "SCALES", "SelectMPConfig"]
