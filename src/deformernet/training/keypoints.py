"""`deformernet train-keypoints`: the Transporter keypoint network on a generated dataset.

    deformernet train-keypoints --data DATA --out RUN [--model.num-keypoints 200] [--epochs 30]

Training pairs are the dataset's (checkpoint, goal) pairs of organized clouds (64 x 64 x 3, one
trajectory's views of one object), source and target swapped with probability `swap` so that
both directions of a motion are seen. The split is by (object, manipulation point) pair, so a
validation object is never seen in training. The loss is the transport reconstruction MSE on
the normalised 4-channel images; "copy-source" (predict the target by the source image) is
logged next to it as the yardstick.

Transport alone does not make keypoint j sit on the same *material* point in both views: on a
deforming object it drifts along the surface, and the heuristic then reads that drift as motion.
With a dataset generated with `--material` (each organized pixel's rest-state position, the
simulator's ground truth) `--correspondence-weight W` adds W x the mean squared distance
between the rest positions under keypoint j in the source and in the target view (in units of
the image normalisation `scale`), so the keypoints learn to track material. Test-time inputs
are unchanged: clouds only. `--init RUN` fine-tunes an earlier keypoint run.

A run folder holds `best/` and `last/` (each `model.safetensors` + `config.json`, written
atomically, no pickle), `metrics.csv` and `resolved_config.json`. config.json also records the
camera the data was rendered with, so `select-mp` can organize clouds read from files
(`models.keypoints.camera_view`). The grasp validation uses `models.grasp`, so this module
never imports control/.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from deformernet.config import save_resolved_config, to_dict
from deformernet.data.dataset import open_organized_datasets
from deformernet.models.grasp import (
    candidates_from_cloud,
    default_top_m,
    keypoint_choice,
    snap_to_candidates,
)
from deformernet.models.keypoints import (
    KeypointNet,
    TransportOutput,
    check_organized,
    normalisation_from_images,
    sample_at,
)
from deformernet.training.config import KeypointTrainConfig
from deformernet.training.mp_regressor import read_manipulation_point

CSV_FIELDS = (
    "epoch",
    "lr",
    "train_loss",
    "val_loss",
    "val_copy_source_loss",
    "val_loss_over_copy_source",
    "val_mp_error_mm",
    "val_random_mp_error_mm",
    "train_correspondence",
    "val_correspondence_mm",
    "epoch_time_s",
)


# -- data --------------------------------------------------------------------------------------


class OrganizedPairs(Dataset):
    """(source, target) organized images of a PairDataset's rows, and with `material` their
    per-pixel rest positions ("source_material", "target_material"); nothing else is read."""

    def __init__(self, pairs: Any, material: bool = False) -> None:
        self.store = pairs.store
        self.rows = np.asarray(pairs.rows)[:, :3]
        self.material = bool(material)
        if self.material and not self.store.has_material:
            raise ValueError(
                f"{self.store.root}: no per-pixel material positions stored; generate the data "
                "with `deformernet generate --material`, or train with --correspondence-weight 0"
            )

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        ci, row, goal = (int(x) for x in self.rows[i])
        read = self.store.read
        item = {
            "source": torch.from_numpy(np.ascontiguousarray(read(ci, "organized", row))).float(),
            "target": torch.from_numpy(np.ascontiguousarray(read(ci, "organized", goal))).float(),
        }
        if self.material:
            for key, r in (("source_material", row), ("target_material", goal)):
                item[key] = torch.from_numpy(np.ascontiguousarray(read(ci, "material", r))).float()
        return item


def correspondence_loss(model: KeypointNet, out: TransportOutput, batch: dict) -> Tensor:
    """Mean squared distance (in `scale` units) between the rest-state positions under each
    keypoint in the source and in the target view: zero when every keypoint tracks material."""
    std = model.cfg.gaussian_std * model.cfg.image_size / 2  # the transport blob, in pixels
    dev = out.source_keypoints.device
    src = sample_at(batch["source_material"].to(dev), out.source_keypoints, std)
    tgt = sample_at(batch["target_material"].to(dev), out.target_keypoints, std)
    return (src - tgt).square().sum(dim=-1).mean() / model.cfg.scale**2


def _camera_from_meta(meta: dict[str, Any]) -> dict[str, Any] | None:
    try:
        cam = meta["config"]["world"]["scene"]["camera"]
    except (KeyError, TypeError):
        return None
    return {k: cam[k] for k in ("position", "target", "fovy", "width", "height") if k in cam}


def _subset_evenly(n: int, limit: int | None) -> list[int]:
    if limit is None or n <= limit:
        return list(range(n))
    return np.unique(np.linspace(0, n - 1, limit).round().astype(int)).tolist()


@torch.no_grad()
def _validate(model: KeypointNet, loader: DataLoader, device: torch.device) -> dict[str, float]:
    model.eval()
    total, copy, corr, n, has_material = 0.0, 0.0, 0.0, 0, False
    for batch in loader:
        s, t = batch["source"].to(device), batch["target"].to(device)
        out = model(s, t)
        b = s.shape[0]
        total += float(out.loss) * b
        copy += float(torch.nn.functional.mse_loss(model.preprocess(s), out.target_input)) * b
        if "source_material" in batch:
            corr += float(correspondence_loss(model, out, batch)) * b
            has_material = True
        n += b
    model.train()
    if n == 0:
        return {}
    metrics = {
        "val_loss": total / n,
        "val_copy_source_loss": copy / n,
        "val_loss_over_copy_source": (total / n) / max(copy / n, 1e-12),
    }
    if has_material:
        # RMS distance (mm) between the material points under matching keypoints
        metrics["val_correspondence_mm"] = math.sqrt(corr / n) * model.cfg.scale * 1000
    return metrics


@dataclass
class _GraspCase:
    initial_cloud: np.ndarray
    goal_cloud: np.ndarray
    initial_organized: np.ndarray
    goal_organized: np.ndarray
    candidates: np.ndarray
    point: np.ndarray


def grasp_cases(pairs: Any, fixed_fraction: float, limit: int) -> list[_GraspCase]:
    """Validation cases for the heuristic: each held-out pair's initial view (first checkpoint
    of its first trajectory) with each trajectory's final view, and the stored grasp point."""
    store = pairs.store
    chunks = sorted({int(c) for c in np.asarray(pairs.rows)[:, 0]})
    cases: list[_GraspCase] = []
    for ci in chunks:
        c = store.chunks[ci]
        first = int(c.traj_start[int(np.argmin(c.traj_index))])
        cloud = store.read(ci, "cloud", first)
        cand = candidates_from_cloud(cloud, f"ymin:{100 * fixed_fraction:g}%")
        init = store.read(ci, "organized", first)
        mp = read_manipulation_point(c.path)
        for end in (c.traj_start + c.traj_count - 1).tolist():
            goal_cloud = store.read(ci, "cloud", int(end))
            goal_org = store.read(ci, "organized", int(end))
            cases.append(_GraspCase(cloud, goal_cloud, init, goal_org, cand, mp))
    if len(cases) > limit:
        keep = np.unique(np.linspace(0, len(cases) - 1, limit).round().astype(int))
        cases = [cases[i] for i in keep]
    return cases


def grasp_errors(model: KeypointNet, cases: list[_GraspCase], seed: int = 0) -> dict[str, float]:
    """Mean distance (mm) of the heuristic's snapped point, and of a random candidate, to the
    stored grasp: whether the keypoints are useful for the task, not just for reconstruction."""
    if not cases:
        return {}
    was = model.training
    model.eval()
    top_m = default_top_m(model.cfg.num_keypoints)
    rng = np.random.default_rng(seed)
    err, rnd = [], []
    for c in cases:
        initial = check_organized(c.initial_organized, "initial organized cloud")
        goal = check_organized(c.goal_organized, "goal organized cloud")
        choice = keypoint_choice(model, initial, goal, top_m)
        point, _ = snap_to_candidates(choice.point, c.candidates)
        err.append(np.linalg.norm(point - c.point))
        rnd.append(np.linalg.norm(c.candidates[rng.integers(len(c.candidates))] - c.point))
    model.train(was)
    return {
        "val_mp_error_mm": float(np.mean(err) * 1000),
        "val_random_mp_error_mm": float(np.mean(rnd) * 1000),
    }


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def train_keypoints(cfg: KeypointTrainConfig) -> Path:
    """Train per `cfg`; returns the run folder (best/ and last/ inside)."""

    sch, compute = cfg.schedule, cfg.compute
    if compute.threads is not None:
        torch.set_num_threads(compute.threads)
    run = Path(cfg.out)
    if (run / "last").exists():
        raise FileExistsError(f"{run}: already holds a keypoint run; choose another --out")
    train_pairs, val_pairs, summary = open_organized_datasets(
        cfg.data, sch.val_fraction, sch.seed, split_by="pair"
    )
    use_material = cfg.correspondence_weight > 0
    train_set = OrganizedPairs(train_pairs, use_material)
    val_set = OrganizedPairs(val_pairs, use_material)
    if len(train_set) == 0:
        raise ValueError(f"--data {cfg.data}: the training split is empty")
    rng = np.random.default_rng(sch.seed)
    picks = rng.choice(len(train_set), min(cfg.normalisation_images, len(train_set)), False)
    center, scale = normalisation_from_images(
        np.stack([train_set[int(i)]["source"].numpy() for i in picks])
    )
    arch = dataclasses.replace(cfg.model, center=center, scale=scale)
    init_model = None
    if cfg.init is not None:
        init_model = KeypointNet.from_pretrained(cfg.init)
        arch = cfg.model = init_model.cfg
    size = train_pairs.store.organized_size
    if size != arch.image_size:
        raise ValueError(
            f"--data {cfg.data}: organized images are {size}x{size}, the model expects "
            f"{arch.image_size} (set --model.image-size {size})"
        )
    run.mkdir(parents=True, exist_ok=True)
    save_resolved_config(run, cfg)
    torch.manual_seed(sch.seed)
    device = torch.device(compute.device)
    model = (init_model if init_model is not None else KeypointNet(arch)).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=sch.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, sch.lr_step_epochs, gamma=sch.lr_gamma)
    gen = torch.Generator().manual_seed(sch.seed)
    loader = DataLoader(train_set, batch_size=sch.batch_size, shuffle=True, generator=gen)
    val_loader = DataLoader(
        torch.utils.data.Subset(val_set, _subset_evenly(len(val_set), cfg.max_val_pairs)),
        batch_size=sch.batch_size,
    )
    cases = grasp_cases(val_pairs, cfg.fixed_fraction, cfg.max_val_goals) if len(val_set) else []
    info_base = {
        "camera": _camera_from_meta(train_pairs.store.meta),
        "inputs": {
            "units": "m",
            "organized": f"{arch.image_size}x{arch.image_size}x3, zero off the object",
        },
        "data": {k: v for k, v in summary.items() if k != "generate_config"},
        "train_config": to_dict(cfg),
    }
    from tqdm import tqdm

    rows: list[dict[str, Any]] = []
    best = math.inf
    swap_rng = np.random.default_rng([sch.seed, 1])
    for epoch in range(sch.epochs):
        t0 = time.perf_counter()
        lr = opt.param_groups[0]["lr"]
        n_steps = len(loader)
        if sch.max_steps_per_epoch is not None:
            n_steps = min(n_steps, sch.max_steps_per_epoch)
        bar = tqdm(
            total=n_steps, desc=f"epoch {epoch + 1}", disable=not compute.progress, leave=False
        )
        loss_sum, corr_sum, seen = 0.0, 0.0, 0
        for step, batch in enumerate(loader):
            if step >= n_steps:
                break
            flip = torch.from_numpy(swap_rng.random(len(batch["source"])) < cfg.swap)
            for a, b in (("source", "target"), ("source_material", "target_material")):
                if a in batch:
                    f = flip[:, None, None, None]
                    batch[a], batch[b] = (
                        torch.where(f, batch[b], batch[a]),
                        torch.where(f, batch[a], batch[b]),
                    )
            s, t = batch["source"], batch["target"]
            out = model(s.to(device), t.to(device))
            total = out.loss
            if use_material:
                corr = correspondence_loss(model, out, batch)
                total = total + cfg.correspondence_weight * corr
                corr_sum += float(corr.detach()) * len(s)
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            loss = float(out.loss.detach())
            if not math.isfinite(float(total.detach())):
                raise FloatingPointError(f"epoch {epoch + 1} step {step}: loss is {loss}")
            loss_sum += loss * len(s)
            seen += len(s)
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4g}")
        bar.close()
        sched.step()
        train_loss = loss_sum / max(seen, 1)
        metrics = _validate(model, val_loader, device)
        metrics.update(grasp_errors(model, cases, sch.seed))
        if use_material:
            metrics["train_correspondence"] = corr_sum / max(seen, 1)
        row = {
            "epoch": epoch + 1,
            "lr": lr,
            "train_loss": train_loss,
            **{k: metrics.get(k, "") for k in CSV_FIELDS if k.startswith(("val_", "train_c"))},
            "epoch_time_s": round(time.perf_counter() - t0, 3),
        }
        info = {**info_base, "epoch": epoch + 1, "metrics": {"train_loss": train_loss, **metrics}}
        score = metrics.get("val_loss", train_loss)
        if "val_correspondence_mm" in metrics:  # the trained objective: transport + W x corr.
            corr_units = (metrics["val_correspondence_mm"] / 1000 / model.cfg.scale) ** 2
            score += cfg.correspondence_weight * corr_units
        if score < best:
            best = score
            model.save_pretrained(run / "best", info)
        model.save_pretrained(run / "last", info)
        rows.append(row)
        _write_csv(run / "metrics.csv", rows)
        val_txt = (
            f" val {metrics['val_loss']:.4g} (copy-source {metrics['val_copy_source_loss']:.4g}),"
            f" grasp error {metrics.get('val_mp_error_mm', float('nan')):.1f} mm (random "
            f"{metrics.get('val_random_mp_error_mm', float('nan')):.1f})"
            + (
                f", correspondence {metrics['val_correspondence_mm']:.1f} mm"
                if "val_correspondence_mm" in metrics
                else ""
            )
            if "val_loss" in metrics
            else ""
        )
        print(f"epoch {epoch + 1}/{sch.epochs}: train {train_loss:.4g}{val_txt}", file=sys.stderr)
    return run


__all__ = [
    "train_keypoints",
]
