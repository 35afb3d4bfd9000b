"""`deformernet train-mp-regressor`: regress the manipulation point from (initial, goal) clouds.

    deformernet train-mp-regressor --data DATA --out RUN [--epochs 60]

The network is DeformerNet itself (shared PointConv encoder, head on goal - initial features)
with its 3 outputs read as the manipulation point minus the initial cloud's centroid, in mm
(the original's `DeformerNetManiPoint` idea; the centroid offset keeps the target translation
invariant). MSE loss, Adam.

Training examples, per (object, manipulation point) pair of the dataset: the *initial* cloud is
the first checkpoint of the pair's first trajectory (the settled object just grasped, before
any motion: the only un-deformed view a pair stores), and every later checkpoint of every one
of the pair's trajectories is a *goal* (each is a shape that grasping this point produced;
`--goals final` keeps only the trajectories' final shapes). The label is the pair's stored
`grasp/manipulation_point`. The split is by pair, so validation objects are unseen.

Output: `best/`, `last/` (DeformerNet checkpoint folders with `role:
manipulation-point-regressor` in config.json), `metrics.csv`, `resolved_config.json`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from deformernet.config import to_dict
from deformernet.data.dataset import TrajectoryStore, split_trajectories
from deformernet.models.deformernet import DEFORMERNET_ROLES, DeformerNet, MPRegressor
from deformernet.training.config import MPRegressorTrainConfig
from deformernet.training.loop import TrainTask, run_task

CSV_FIELDS = (
    "epoch",
    "lr",
    "train_mse_mm2",
    "val_mean_error_mm",
    "val_snapped_error_mm",
    "val_mean_offset_baseline_mm",
    "epoch_time_s",
)


def read_manipulation_point(path: str | os.PathLike[str], arms: int = 1) -> np.ndarray:
    """A chunk's stored `grasp/manipulation_point` (3,), checked; errors name the file. With
    `arms=2`, (2, 3): arm 0's and arm 1's (`grasp/manipulation_point2`, two-arm data)."""
    keys = ("grasp/manipulation_point", "grasp/manipulation_point2")[:arms]
    points = []
    try:
        with h5py.File(path, "r") as f:
            for key in keys:
                if key not in f:
                    raise KeyError(f"no {key}" + (": one-arm data" if key.endswith("2") else ""))
                points.append(np.asarray(f[key][()], dtype=np.float64).reshape(-1))
    except (OSError, KeyError) as exc:
        raise ValueError(f"{path}: no readable {' and '.join(keys)} ({exc})") from exc
    for key, mp in zip(keys, points, strict=True):
        if mp.shape != (3,) or not np.isfinite(mp).all():
            raise ValueError(f"{path}: {key} is {mp.tolist()}, not a 3D point")
    return points[0] if arms == 1 else np.stack(points)


class ManipulationPointPairs(Dataset):
    """Items {"cloud": initial (P, 3), "goal": (P, 3), "dx": point - centroid(initial) (3,)}
    (`arms=2`: "dx" (2, 3), arm 0's point then arm 1's, from two-arm data).

    The `dx` key lets the trainer's geometry cache and collate function serve it unchanged.
    """

    def __init__(
        self, store: Any, pairs: Sequence[int] | None = None, goals: str = "all", arms: int = 1
    ) -> None:
        if goals not in ("all", "final"):
            raise ValueError(f"goals: 'all' or 'final', got {goals!r}")
        if arms not in (1, 2):
            raise ValueError(f"arms: 1 or 2, got {arms!r}")
        self.store = store
        wanted = None if pairs is None else {int(p) for p in pairs}
        self.examples: list[tuple[int, int, int]] = []  # (chunk, initial row, goal row)
        self.points: dict[int, np.ndarray] = {}
        for ci, c in enumerate(store.chunks):
            if wanted is not None and c.pair_index not in wanted:
                continue
            first = int(np.argmin(c.traj_index))
            initial = int(c.traj_start[first])
            ends = set((c.traj_start + c.traj_count - 1).tolist())
            rows = sorted(ends) if goals == "final" else range(c.n_checkpoints)
            self.points[ci] = read_manipulation_point(c.path, arms)
            self.examples += [(ci, initial, int(r)) for r in rows if int(r) != initial]
        self._centroid: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.examples)

    def _initial(self, ci: int, row: int) -> np.ndarray:
        return np.ascontiguousarray(self.store.read(ci, "cloud", row), dtype=np.float32)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        ci, row, goal = self.examples[i]
        initial = self._initial(ci, row)
        centroid = initial.astype(np.float64).mean(axis=0)
        label = (self.points[ci] - centroid).astype(np.float32)
        return {
            "cloud": torch.from_numpy(initial),
            "goal": torch.from_numpy(
                np.ascontiguousarray(self.store.read(ci, "cloud", goal), dtype=np.float32)
            ),
            "dx": torch.from_numpy(label),
        }


def _object_summary(config: dict[str, Any]) -> dict[str, Any]:
    """What objects a dataset holds: its mixed families, else its one shape and stiffness.

    A mixed dataset (`--mix.families`) still records the `--shape`/`--stiffness` defaults,
    which it does not use, so those are not reported for it.
    """
    families = (config.get("mix") or {}).get("families")
    if families:
        return {"families": list(families), "shape": None, "stiffness_kpa": None}
    return {"shape": config.get("shape"), "stiffness_kpa": config.get("stiffness")}


def open_mp_datasets(
    path: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    val_fraction: float,
    seed: int,
    goals: str = "all",
    arms: int = 1,
) -> tuple[Dataset, Dataset, dict[str, Any]]:
    """(train, val, summary), split by pair with the dataset layer's seeded shuffle; `arms=2`
    labels both grasp points of two-arm data (`ManipulationPointPairs`).

    Several folders are read as one: each is split with the same seed and the splits are
    concatenated, so a folder's examples are the same whichever others it is read with.
    """

    paths = [path] if isinstance(path, (str, os.PathLike)) else list(path)
    if not paths:
        raise ValueError("data: give at least one dataset folder")
    trains, vals, summaries = [], [], []
    for p in paths:
        store = TrajectoryStore(p)
        pairs = np.array(sorted(c.pair_index for c in store.chunks), dtype=np.int64)
        train_p, val_p = split_trajectories(pairs, val_fraction, seed)
        train = ManipulationPointPairs(store, train_p.tolist(), goals, arms)
        val = ManipulationPointPairs(store, val_p.tolist(), goals, arms)
        trains.append(train)
        vals.append(val)
        summaries.append(
            {
                "path": str(store.root),
                "goals": goals,
                "initial": "first checkpoint of each pair's first trajectory "
                "(un-deformed, grasped)",
                "label": (
                    "grasp/manipulation_point - centroid(initial cloud), metres"
                    if arms == 1
                    else "grasp/manipulation_point and grasp/manipulation_point2 - "
                    "centroid(initial cloud), metres"
                ),
                "pairs": {"train": len(train_p), "val": len(val_p)},
                "examples": {"train": len(train), "val": len(val)},
                "val_pairs": val_p.tolist(),
                "seed": int(seed),
                **_object_summary(store.meta.get("config", {})),
            }
        )
    if len(paths) == 1:
        return trains[0], vals[0], summaries[0]
    summary = {
        "datasets": summaries,
        "pairs": {k: sum(s["pairs"][k] for s in summaries) for k in ("train", "val")},
        "examples": {k: sum(s["examples"][k] for s in summaries) for k in ("train", "val")},
        "goals": goals,
        "seed": int(seed),
    }
    return ConcatDataset(trains), ConcatDataset(vals), summary


@torch.no_grad()
def _validate(
    model: DeformerNet,
    loader: DataLoader,
    scale: float,
    mean_offset: torch.Tensor,
    device: torch.device,
) -> dict[str, float]:
    """Mean 3D error (mm) raw, snapped to the initial cloud, and of the mean-offset baseline."""
    model.eval()
    err, snapped, base, n = 0.0, 0.0, 0.0, 0
    for batch in loader:
        b = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in batch.items()}
        pred = model(b["cloud"], b["goal"], b.get("cloud_geometry"), b.get("goal_geometry"))
        target = b["dx"] * scale
        err += float((pred - target).norm(dim=-1).sum())
        base += float((mean_offset.to(device) - target).norm(dim=-1).sum())
        centroid = b["cloud"].double().mean(dim=1, keepdim=True)
        point = centroid[:, 0] + pred.double() / scale
        nearest = (b["cloud"].double() - point[:, None]).norm(dim=-1).argmin(dim=1)
        snap = b["cloud"].double()[torch.arange(len(point)), nearest]
        truth = centroid[:, 0] + b["dx"].double()
        snapped += float((snap - truth).norm(dim=-1).sum()) * 1000.0
        n += len(target)
    model.train()
    if n == 0:
        return {}
    unit = 1000.0 / scale  # loss units -> mm
    return {
        "val_mean_error_mm": err / n * unit,
        "val_snapped_error_mm": snapped / n,
        "val_mean_offset_baseline_mm": base / n * unit,
    }


class RegressorTask(TrainTask):
    """The regressor's label for the shared loop: point - centroid(initial) in mm, MSE."""

    command = "train-mp-regressor"
    title = "regressor"
    csv_fields = CSV_FIELDS
    score_key = "val_mean_error_mm"
    fallback_key = "train_mse_mm2"
    cfg: MPRegressorTrainConfig

    @property
    def max_val_examples(self) -> int | None:
        return self.cfg.max_val_examples

    def build_model(self) -> MPRegressor:
        cfg = self.cfg
        if cfg.init is None:
            return MPRegressor(cfg.model)
        source = DeformerNet.from_pretrained(cfg.init, roles=DEFORMERNET_ROLES)
        model = MPRegressor.from_model(source)
        if model.cfg.out_dim != 3:
            raise ValueError(f"--init {cfg.init}: has {model.cfg.out_dim} outputs, need 3")
        cfg.model = model.cfg
        return model

    def open_data(self) -> tuple[Dataset, Dataset, dict[str, Any]]:
        cfg = self.cfg
        return open_mp_datasets(cfg.data, cfg.schedule.val_fraction, cfg.schedule.seed, cfg.goals)

    def prepare(self, train_set: Dataset, summary: dict[str, Any]) -> None:
        picks = range(0, len(train_set), max(1, len(train_set) // 512))  # type: ignore[arg-type]
        mean_offset = torch.stack([train_set[i]["dx"].double() for i in picks]).mean(0)
        self.mean_offset_units = (mean_offset * self.cfg.label_scale).float()

    def loss(self, out: Tensor, batch: dict[str, Any], n: int) -> tuple[Tensor, dict[str, Tensor]]:
        sq = (out - batch["dx"] * self.cfg.label_scale).square()
        objective = sq.mean() if len(sq) == n else sq.sum() / (n * sq.shape[-1])
        return objective, {"loss": objective.detach()}

    def step_sums(self, sums: dict[str, Tensor], n: int) -> dict[str, float]:
        return {"train_mse_mm2": float(sums["loss"]) * n}

    def validate(self, model: torch.nn.Module, loader: DataLoader, ctx: Any) -> dict[str, float]:
        scale = self.cfg.label_scale
        return _validate(model, loader, scale, self.mean_offset_units, ctx.device)  # type: ignore[arg-type]

    def info(self, summary: dict[str, Any], ctx: Any) -> dict[str, Any]:
        return {
            "labels": {
                "quantity": "manipulation point - centroid(initial cloud)",
                "units": "mm",
                "scale_from_metres": self.cfg.label_scale,
            },
            "inputs": {
                "units": "m",
                "num_points": self.cfg.model.encoder.num_points,
                "order": "(initial, goal)",
            },
            "data": summary,
            "train_config": to_dict(self.cfg),
        }

    def message(self, epoch: int, train: dict[str, float], metrics: dict[str, float]) -> str:
        txt = f" val error {metrics['val_mean_error_mm']:.2f} mm" if metrics else ""
        return f"train {train['train_mse_mm2']:.4g} mm^2{txt}"


def train_mp_regressor(cfg: MPRegressorTrainConfig, command: str | None = None) -> Path:
    """Train per `cfg` with the shared loop; returns the run folder (best/ and last/ inside).

    `command`: the command line recorded in the run's provenance (default: sys.argv).
    """
    return run_task(RegressorTask(cfg), command)


__all__ = [
    "ManipulationPointPairs",
    "RegressorTask",
    "open_mp_datasets",
    "read_manipulation_point",
    "train_mp_regressor",
]
