"""`deformernet train`: single-process or torchrun (DistributedDataParallel) training.

    deformernet train --data DATA --out RUN [--epochs 150] [--device cuda] [--resume]
    torchrun --nproc_per_node 2 -m deformernet.commands.train --data DATA --out RUN

Loss: MSE on the tool displacement in millimetres (labels in metres x `label_scale`). With
`--model.rotation`, on data generated with tool rotations (`generate --rotation-max-deg`), the
head also predicts the tool's turn and the loss is `pose_loss` (translation MSE + weighted
geodesic angle). With `--model.arms 2`, on data generated with two arms (`generate --world.arms
2`), the head predicts both tools' displacements and the loss is `pose_loss` on the two
translations. Each epoch ends with validation, a CSV row, TensorBoard scalars and two
checkpoint folders: `last/` (resumable: model, optimizer, scheduler, epoch) and `best/` (lowest
validation MSE; for a pose head, lowest validation `pose_loss`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Subset

from deformernet.config import to_dict
from deformernet.data.dataset import open_pair_datasets
from deformernet.models.deformernet import DEFORMERNET_ROLES, ArmMotion, DeformerNet
from deformernet.models.rotation import geodesic_angle
from deformernet.training.config import ROTATION_WEIGHT, LoopOptions, TrainConfig
from deformernet.training.loop import Dist as _Dist
from deformernet.training.loop import (
    TrainTask,
    autocast,
    optimizer_step,
    run_task,
    slice_geometry,
    to_device,
)
from deformernet.training.precompute import distinct_goals
from deformernet.training.synthetic import SyntheticPairDataset

CSV_FIELDS = (
    "epoch",
    "lr",
    "train_mse_mm2",
    "val_mse_mm2",
    "val_rmse_mm",
    "val_mae_mm",
    "val_mean_error_mm",
    "val_zero_mse_mm2",
    "val_mean_baseline_rmse_mm",
    "val_rmse_over_mean_baseline",
    "epoch_time_s",
    "train_samples_per_s",
)

POSE_CSV_FIELDS = (
    *CSV_FIELDS[:3],
    "train_angle_deg",
    "train_pose_loss",
    *CSV_FIELDS[3:7],
    "val_angle_deg",
    "val_pose_loss",
    CSV_FIELDS[7],
    "val_zero_angle_deg",
    *CSV_FIELDS[8:],
)
"""The columns of a pose head's run (`--model.rotation`): today's, plus the mean geodesic angle
(degrees) between predicted and labelled rotations, the `pose_loss` objective, and the angle
of predicting no turn (the labels' mean angle: the yardstick for the rotation)."""

TWO_ARM_CSV_FIELDS = (
    *CSV_FIELDS[:5],
    "val_arm0_rmse_mm",
    "val_arm1_rmse_mm",
    *CSV_FIELDS[5:],
)
"""The columns of a two-arm run (`--model.arms 2`): today's, over both arms' six coordinates,
plus each arm's validation translation RMSE (mm)."""


def _open_data(cfg: TrainConfig) -> tuple[Dataset, Dataset, dict[str, Any]]:
    """The train/val split: `synthetic:N` (smoke tests) or a dataset folder via deformernet.data."""
    if cfg.data.startswith("synthetic:"):
        try:
            n = int(cfg.data.split(":", 1)[1])
        except ValueError as exc:
            raise ValueError(f"--data {cfg.data}: expected synthetic:N with an integer N") from exc
        sch = cfg.schedule
        full = SyntheticPairDataset(n, seed=sch.seed, num_points=cfg.model.encoder.num_points)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(sch.seed)).tolist()
        n_val = int(round(sch.val_fraction * n))
        if sch.val_fraction > 0 and n > 1:
            n_val = min(max(n_val, 1), n - 1)
        train, val = Subset(full, order[n_val:]), Subset(full, order[:n_val])
        summary = {**full.summary(), "train_pairs": len(train), "val_pairs": len(val)}
        return train, val, summary

    train, val, summary = open_pair_datasets(
        cfg.data, cfg.schedule.val_fraction, cfg.schedule.seed, pairing=cfg.pairing
    )
    summary = {**dict(summary), "train_pairs": len(train), "val_pairs": len(val)}
    return train, val, summary


@torch.no_grad()
def evaluate(
    model: DeformerNet,
    loader: DataLoader,
    cfg: TrainConfig,
    ctx: _Dist,
    label_mean_mm: torch.Tensor | None = None,
) -> dict[str, float]:
    """Validation metrics in millimetres, summed over every process's shard.

    With `label_mean_mm` (the training labels' mean) the predict-the-mean baseline is measured
    on the same pairs: the yardstick for "the network learned something". A one-arm rotation
    head (`--model.rotation`) is measured on its translation as above and adds `val_angle_deg`
    (mean geodesic angle to the rotation labels), `val_pose_loss` (`pose_loss`'s objective) and
    `val_zero_angle_deg` (the same angle for a prediction of no turn). A two-arm head is
    measured over both arms' coordinates (`val_mean_error_mm`: the mean per-arm error norm) and
    adds each arm's RMSE, `val_arm0_rmse_mm` and `val_arm1_rmse_mm`.
    """
    model.eval()
    rotating = bool(model.cfg.rotation)
    arms = int(model.cfg.arms)
    sums = torch.zeros((8 if rotating else 6) + (arms if arms > 1 else 0), dtype=torch.float64)
    mean = None
    if label_mean_mm is not None:
        shape = (1, 3) if arms == 1 else (1, arms, 3)
        mean = label_mean_mm.double().reshape(shape)
    for batch in loader:
        batch = to_device(batch, ctx.device)
        with autocast(cfg.loop.bf16, ctx.device):
            pred = model(
                batch["cloud"], batch["goal"], batch["cloud_geometry"], batch["goal_geometry"]
            )
        target = batch["dx"] * cfg.label_scale
        angles: list[Tensor] = []
        if rotating:
            motion = model.split_output(pred.float())
            pred = motion.translation.reshape(target.shape)
            assert motion.rotation is not None
            label = batch["rotation"].float()
            eye = torch.eye(3, device=label.device).expand_as(label)
            angles = [
                geodesic_angle(r, label).double().sum().cpu() for r in (motion.rotation[:, 0], eye)
            ]
        elif arms > 1:
            pred = model.split_output(pred.float()).translation
        err = (pred.float() - target).double().cpu()
        t = target.double().cpu()
        per_arm = list(err.square().sum(dim=(0, 2))) if arms > 1 else []
        sums += torch.stack(
            [
                err.square().sum(),
                err.abs().sum(),
                err.norm(dim=-1).sum(),
                torch.tensor(float(err.shape[0]), dtype=torch.float64),
                t.square().sum(),
                (t - mean).square().sum() if mean is not None else torch.tensor(0.0).double(),
                *angles,
                *per_arm,
            ]
        )
    model.train()
    if ctx.world > 1:
        dist.all_reduce(sums)
    sse, sae, snorm, count, szero, smean = sums.tolist()[:6]
    if count == 0:
        return {}
    dims = 3.0 * count * arms
    out = {
        "val_mse_mm2": sse / dims,
        "val_rmse_mm": math.sqrt(sse / dims),
        "val_mae_mm": sae / dims,
        "val_mean_error_mm": snorm / (count * arms),
        "val_zero_mse_mm2": szero / dims,
    }
    if arms > 1:
        for a, arm_sse in enumerate(sums.tolist()[-arms:]):
            out[f"val_arm{a}_rmse_mm"] = math.sqrt(arm_sse / (3.0 * count))
    if mean is not None:
        out["val_mean_baseline_rmse_mm"] = math.sqrt(smean / dims)
        out["val_rmse_over_mean_baseline"] = out["val_rmse_mm"] / max(
            out["val_mean_baseline_rmse_mm"], 1e-12
        )
    if rotating:
        angle_mean = float(sums[6]) / count
        out["val_angle_deg"] = math.degrees(angle_mean)
        out["val_pose_loss"] = out["val_mse_mm2"] + cfg.rotation_weight * angle_mean
        out["val_zero_angle_deg"] = math.degrees(float(sums[7]) / count)
    return out


def _train_label_mean(summary: dict[str, Any], train_set: Dataset) -> torch.Tensor:
    """Mean training label (m; per arm, 2 x 3, for two-arm data): from the dataset's statistics
    when it has them, else computed."""
    stats = summary.get("label_stats", {}).get("train", {}) if isinstance(summary, dict) else {}
    if "mean" in stats:
        return torch.tensor(stats["mean"], dtype=torch.float64)
    shape = tuple(train_set[0]["dx"].shape) if len(train_set) else (3,)
    total = torch.zeros(shape, dtype=torch.float64)
    for i in range(len(train_set)):
        total += train_set[i]["dx"].double()
    return total / max(len(train_set), 1)


def pose_loss(
    motion: ArmMotion,
    target_translation: Tensor,
    target_rotation: Tensor | None = None,
    rotation_weight: float = ROTATION_WEIGHT,
    n: int | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """(objective, sums) of a pose head's output (`DeformerNet.split_output`) against labels
    [B, arms, 3] (label units) and [B, arms, 3, 3] (rotation matrices; None without rotation).

    The objective is the MSE over every translation coordinate plus, per arm, `rotation_weight`
    x that arm's mean geodesic angle (radians), the arms' terms added; as a `TrainTask.loss`,
    it is this chunk's share of the mean over a batch of `n` examples (default: this chunk).
    `sums`: the translations' squared error `sse` and the angles' sum `angle_sum` (detached).
    """
    translation = motion.translation.float()
    if translation.shape != target_translation.shape:
        raise ValueError(
            f"pose_loss: translations {tuple(translation.shape)} against labels "
            f"{tuple(target_translation.shape)}"
        )
    batch, arms = translation.shape[:2]
    n = batch if n is None else n
    sse = (translation - target_translation).square().sum()
    objective = sse / (n * arms * translation.shape[-1])
    sums = {"sse": sse.detach()}
    if (motion.rotation is None) != (target_rotation is None):
        raise ValueError("pose_loss: give rotation labels exactly when the head has rotation")
    if motion.rotation is not None and target_rotation is not None:
        angle = geodesic_angle(motion.rotation.float(), target_rotation.float()).sum()
        objective = objective + rotation_weight * angle / n
        sums["angle_sum"] = angle.detach()
    return objective, sums


def _has_rotation_labels(train_set: Dataset) -> bool:
    """Whether the training pairs carry rotation labels (data made with `--rotation-max-deg`)."""
    return getattr(train_set, "rotation", None) is not None


def _label_arms(train_set: Dataset) -> int:
    """Tools the training labels move: 2 for data made with `--world.arms 2`, else 1."""
    return int(getattr(train_set, "arms", 1))


class DisplacementTask(TrainTask):
    """DeformerNet's label: the tool displacement (mm), MSE; torchrun, resume, bf16, compile.

    With a one-arm rotation head (`--model.rotation`) on data with rotation labels, the label
    is the tool's displacement and turn, the loss `pose_loss`, and best/ is picked by the
    validation `pose_loss`. With a two-arm head (`--model.arms 2`) on two-arm data, the label is
    both tools' displacements and the loss `pose_loss` on the two translations (the MSE over
    their six coordinates); the loop and everything else are the same.
    """

    command = "train"
    title = "training"
    csv_fields = CSV_FIELDS
    score_key = "val_mse_mm2"
    fallback_key = "train_mse_mm2"
    distributed = True
    resumable = True
    cfg: TrainConfig

    def __init__(self, cfg: TrainConfig) -> None:
        super().__init__(cfg)
        self._split: Callable[[Tensor], ArmMotion] | None = None
        """The model's `split_output` (set by `build_model`): raw outputs -> translation and
        rotation."""
        self._set_head()

    @property
    def rotating(self) -> bool:
        """Whether the run trains a one-arm rotation head (translation + 6-D rotation)."""
        return bool(self.cfg.model.rotation) and self.cfg.model.arms == 1

    @property
    def two_arm(self) -> bool:
        """Whether the run trains a two-arm translation head (6 outputs)."""
        return self.cfg.model.arms == 2 and not self.cfg.model.rotation

    def _set_head(self) -> None:
        """The CSV columns and the metric picking best/ follow the head."""
        if self.rotating:
            self.csv_fields = POSE_CSV_FIELDS
            self.score_key, self.fallback_key = "val_pose_loss", "train_pose_loss"
        elif self.two_arm:
            self.csv_fields = TWO_ARM_CSV_FIELDS
            self.score_key, self.fallback_key = "val_mse_mm2", "train_mse_mm2"
        else:
            self.csv_fields = CSV_FIELDS
            self.score_key, self.fallback_key = "val_mse_mm2", "train_mse_mm2"

    def build_model(self) -> DeformerNet:
        if self.cfg.init is None:
            model = DeformerNet(self.cfg.model)
        else:
            source = DeformerNet.from_pretrained(self.cfg.init, roles=DEFORMERNET_ROLES)
            asked = self.cfg.model
            if asked.pose_head and not source.cfg.pose_head:
                model = DeformerNet.widened_from(source, asked.arms, asked.rotation)
            else:
                model = DeformerNet.from_model(source)  # its architecture is the run's
            self.cfg.model = model.cfg
        self._set_head()
        self._split = model.split_output
        return model

    def open_data(self) -> tuple[Dataset, Dataset, dict[str, Any]]:
        return _open_data(self.cfg)

    def check_data(self, train_set: Dataset) -> None:
        labelled = _has_rotation_labels(train_set)
        arms = _label_arms(train_set)
        if self.cfg.model.arms > 1 and self.cfg.model.rotation:
            raise ValueError(
                f"--model.arms {self.cfg.model.arms} --model.rotation {self.cfg.model.rotation}: "
                "no dataset holds two arms' rotations yet; train the two-arm head without "
                "--model.rotation"
            )
        if self.cfg.model.arms != arms:
            if arms == 1:
                raise ValueError(
                    f"--model.arms {self.cfg.model.arms}: --data {self.cfg.data} holds one arm's "
                    "labels; generate data with --world.arms 2, or train with --model.arms 1"
                )
            raise ValueError(
                f"--data {self.cfg.data}: holds labels for {arms} arms (generated with "
                f"--world.arms {arms}); train a two-arm head on it with --model.arms {arms}"
            )
        if self.rotating and not labelled:
            raise ValueError(
                f"--model.rotation: --data {self.cfg.data} holds no tool rotations (translation "
                "only); train it without --model.rotation, or generate data with "
                "--rotation-max-deg"
            )
        if not self.rotating and labelled:
            raise ValueError(
                f"--data {self.cfg.data}: holds tool rotation labels (generated with "
                "--rotation-max-deg); train a pose head on it with --model.rotation"
            )

    def prepare(self, train_set: Dataset, summary: dict[str, Any]) -> None:
        self.label_mean_mm = _train_label_mean(summary, train_set) * self.cfg.label_scale

    def forward(self, model: torch.nn.Module, batch: dict[str, Any]) -> Tensor:
        """The batch's displacements; a goal cloud shared by several pairs of the chunk (see
        `GoalGroupedSampler`) is encoded once (`goal_rows`), which leaves the outputs and
        gradients those of the full batch."""
        key = batch.get("goal_key")
        if key is None:
            return super().forward(model, batch)
        first, rows = distinct_goals(key)
        if len(first) == len(key):  # no goal shared in this chunk
            return super().forward(model, batch)
        goal_geometry = slice_geometry(batch["goal_geometry"], first)
        return model(
            batch["cloud"], batch["goal"][first], batch["cloud_geometry"], goal_geometry, rows
        )

    def loss(self, out: Tensor, batch: dict[str, Any], n: int) -> tuple[Tensor, dict[str, Tensor]]:
        target = batch["dx"] * self.cfg.label_scale
        if self.rotating:
            assert self._split is not None, "build_model() first"
            motion = self._split(out.float())
            return pose_loss(
                motion,
                target[:, None],
                batch["rotation"][:, None],
                rotation_weight=self.cfg.rotation_weight,
                n=n,
            )
        if self.two_arm:
            assert self._split is not None, "build_model() first"
            return pose_loss(self._split(out.float()), target, n=n)
        sse = (out.float() - target).square().sum()
        return sse / (n * target.shape[-1]), {"sse": sse.detach()}

    def step_sums(self, sums: dict[str, Tensor], n: int) -> dict[str, float]:
        if self.two_arm:
            return {"train_mse_mm2": float(sums["sse"]) / (n * 6) * n}
        mse = float(sums["sse"]) / (n * 3) * n
        if not self.rotating:
            return {"train_mse_mm2": mse}
        angle = float(sums["angle_sum"])
        return {
            "train_mse_mm2": mse,
            "train_angle_deg": math.degrees(angle),
            "train_pose_loss": mse + self.cfg.rotation_weight * angle,
        }

    def validate(self, model: torch.nn.Module, loader: DataLoader, ctx: _Dist) -> dict[str, float]:
        return evaluate(model, loader, self.cfg, ctx, self.label_mean_mm)  # type: ignore[arg-type]

    def info(self, summary: dict[str, Any], ctx: _Dist) -> dict[str, Any]:
        labels: dict[str, Any] = {
            "quantity": "tool displacement",
            "units": "mm",
            "scale_from_metres": self.cfg.label_scale,
        }
        if self.rotating:
            labels.update(
                quantity="tool displacement and rotation",
                head="translation (3) + 6-D rotation (6)",
                rotation="R_goal @ R_current^T, world frame",
                loss="pose_loss",
                rotation_weight=self.cfg.rotation_weight,
            )
        elif self.two_arm:
            labels.update(
                quantity="two tools' displacements",
                head="2 arms x translation (3), arm 0 first",
                loss="pose_loss",
                arms=2,
            )
        return {
            "labels": labels,
            "inputs": {"units": "m", "num_points": self.cfg.model.encoder.num_points},
            "data": summary,
            "train_config": to_dict(self.cfg),
            "world_size": ctx.world,
        }

    @property
    def options(self) -> LoopOptions:
        return self.cfg.loop

    def micro_batch(self, device: torch.device, per_rank: int) -> int:
        return self.cfg.loop.micro_batch or (8 if device.type == "cpu" else per_rank)

    def load_resume_weights(self, model: torch.nn.Module, last: Path) -> None:
        loaded = DeformerNet.from_pretrained(last)
        if to_dict(loaded.cfg) != to_dict(self.cfg.model):
            raise ValueError(
                f"{last}: its architecture differs from this run's --model settings; resume "
                "with the settings the run started with (see resolved_config.json)"
            )
        model.load_state_dict(loaded.state_dict())

    def message(self, epoch: int, train: dict[str, float], metrics: dict[str, float]) -> str:
        val_txt = f" val_rmse {metrics['val_rmse_mm']:.3g} mm" if metrics else ""
        if self.rotating and metrics:
            val_txt += f" val_angle {metrics['val_angle_deg']:.3g} deg"
        if self.two_arm and metrics:
            val_txt += (
                f" (arm 0 {metrics['val_arm0_rmse_mm']:.3g}, arm 1 "
                f"{metrics['val_arm1_rmse_mm']:.3g})"
            )
        return f"train_mse {train['train_mse_mm2']:.4g} mm^2{val_txt}"


def train_step(
    model: torch.nn.Module,
    batch: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    cfg: TrainConfig,
    micro_batch: int,
    device: torch.device,
) -> float:
    """One optimizer step on a displacement batch in chunks of `micro_batch` (accumulated
    gradients, see `loop.optimizer_step`). Returns the batch MSE (mm^2)."""
    task = DisplacementTask(cfg)
    task._split = getattr(model, "module", model).split_output  # type: ignore[operator]
    sums = optimizer_step(model, batch, optimizer, task, micro_batch, device, cfg.loop.bf16)
    return float(sums["sse"]) / (batch["cloud"].shape[0] * batch["dx"][0].numel())


def run_training(cfg: TrainConfig, command: str | None = None) -> Path:
    """Train per `cfg`; returns the run folder (best/ and last/ checkpoints inside).

    `command`: the command line recorded in the run's provenance (default: sys.argv).
    """
    return run_task(DisplacementTask(cfg), command)


__all__ = [
    "POSE_CSV_FIELDS",
    "TWO_ARM_CSV_FIELDS",
    "DisplacementTask",
    "evaluate",
    "pose_loss",
    "run_training",
    "train_step",
]
