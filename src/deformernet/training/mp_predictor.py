"""`deformernet train-mp-predictor`: a dense score over the initial cloud, given the goal.

    deformernet train-mp-predictor --data DATA --out RUN [--epochs 60] [--sigma 0.01]

The network is `models.mp_predictor.MPPredictor` (shared PointConv encoder on both clouds,
feature propagation to the initial cloud's points, one logit per point). The examples are the
regressor's (`training.mp_regressor.ManipulationPointPairs`, split by pair): the initial cloud
is the first checkpoint of a pair's first trajectory, every later checkpoint is a goal, the
label is the pair's `grasp/manipulation_point`.

Target: a soft distribution over the initial cloud's points, softmax_i(-d_i^2 / (2 sigma^2)),
d_i the distance of point i to the label. Loss: the cross-entropy between it and the predicted
softmax over the points. Its floor is the target's entropy, so the log also reports
`kl` = cross-entropy - entropy (0 for a perfect fit; same gradient). Validation: the mean
distance (mm) of the arg-max point to the label, against a uniformly random point of the same
cloud (its expected distance) and the nearest cloud point (the floor).

Output: `best/`, `last/` (checkpoint folders with `role: mp_predictor` in config.json),
`metrics.csv`, `resolved_config.json`.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader

from deformernet.config import from_dict, parse_command, save_resolved_config, to_dict
from deformernet.models.config import PREDICTOR_ROLE
from deformernet.models.mp_predictor import MPPredictor, MPPredictorConfig
from deformernet.models.zoo import asset_path
from deformernet.training.config import MPPredictorTrainConfig
from deformernet.training.mp_regressor import open_mp_datasets

CSV_FIELDS = (
    "epoch",
    "lr",
    "train_ce",
    "train_kl",
    "val_ce",
    "val_kl",
    "val_argmax_error_mm",
    "val_random_baseline_mm",
    "val_nearest_point_mm",
    "epoch_time_s",
)


def soft_target(cloud: Tensor, point: Tensor, sigma: float) -> Tensor:
    """[B, N] distribution over the points of `cloud` [B, N, 3]: softmax(-d^2 / (2 sigma^2)).

    d is each point's distance to `point` [B, 3] (metres); computed in float64.
    """
    if not sigma > 0:
        raise ValueError(f"sigma: must be positive, got {sigma}")
    sq = (cloud.double() - point.double().unsqueeze(1)).square().sum(-1)
    return torch.softmax(-sq / (2.0 * sigma * sigma), dim=-1).to(cloud.dtype)


def soft_cross_entropy(logits: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Per-example (cross-entropy, KL = cross-entropy - entropy(target)), both [B]."""
    target = target.to(torch.float32)
    ce = -(target * torch.log_softmax(logits.float(), dim=-1)).sum(-1)
    entropy = -torch.special.xlogy(target, target).sum(-1)
    return ce, ce - entropy


def _label_points(batch: dict[str, Any]) -> Tensor:
    """The labelled manipulation points [B, 3]: the items carry point - centroid(initial)."""
    return batch["cloud"].double().mean(dim=1) + batch["dx"].double()


@torch.no_grad()
def _validate(
    model: MPPredictor, loader: DataLoader, sigma: float, device: torch.device
) -> dict[str, float]:
    """Loss, and the mean distance (mm) to the label of the arg-max / a random / the nearest
    point of each initial cloud."""
    model.eval()
    ce_sum, kl_sum, arg, rnd, near, n = 0.0, 0.0, 0.0, 0.0, 0.0, 0
    for batch in loader:
        b = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in batch.items()}
        logits = model(b["cloud"], b["goal"], b.get("cloud_geometry"), b.get("goal_geometry"))
        truth = _label_points(b)
        ce, kl = soft_cross_entropy(logits, soft_target(b["cloud"], truth, sigma))
        dist = (b["cloud"].double() - truth.unsqueeze(1)).norm(dim=-1)  # [B, N]
        best = logits.argmax(dim=1)
        arg += float(dist[torch.arange(len(best)), best].sum())
        rnd += float(dist.mean(dim=1).sum())
        near += float(dist.min(dim=1).values.sum())
        ce_sum += float(ce.sum())
        kl_sum += float(kl.sum())
        n += len(best)
    model.train()
    if n == 0:
        return {}
    return {
        "val_ce": ce_sum / n,
        "val_kl": kl_sum / n,
        "val_argmax_error_mm": arg / n * 1000.0,
        "val_random_baseline_mm": rnd / n * 1000.0,
        "val_nearest_point_mm": near / n * 1000.0,
    }


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def _init_encoder(model_cfg: MPPredictorConfig, source: str) -> tuple[MPPredictorConfig, dict]:
    """(the config with the source's encoder, the encoder's weights) from a DeformerNet folder."""
    from deformernet.training.checkpoint import load_init_model

    init = load_init_model(source)
    enc = init.cfg.encoder
    if len(enc.npoints) + 1 != len(model_cfg.fp):
        raise ValueError(
            f"--init {source}: its encoder has {len(enc.npoints)} sampled layers, --model.fp "
            f"has {len(model_cfg.fp)} levels (need {len(enc.npoints) + 1})"
        )
    return dataclasses.replace(model_cfg, encoder=enc), init.encoder.state_dict()


def _shipped_path(source: str, kind: str) -> str:
    """`shipped:<name>` -> the package's assets/<kind>/<name>; anything else unchanged."""
    if source.startswith("shipped:"):
        return str(asset_path(kind, source.removeprefix("shipped:")))
    return source


def _is_predictor(source: str) -> bool:
    """Whether --init names a predictor checkpoint (a shipped one, a run or a folder)."""
    from deformernet.training.checkpoint import read_checkpoint_config, resolve_run_dir

    if source.startswith("shipped:"):
        name = source.removeprefix("shipped:")
        return (asset_path("mp_predictor", name) / "config.json").is_file()
    config = read_checkpoint_config(resolve_run_dir(source), None)
    return config.get("role") == PREDICTOR_ROLE


def train_mp_predictor(cfg: MPPredictorTrainConfig) -> Path:
    """Train per `cfg`; returns the run folder (best/ and last/ inside)."""
    from torch.utils.data import Subset

    from deformernet.training.checkpoint import save_checkpoint
    from deformernet.training.precompute import GeometryCache, collate_pairs

    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    run = Path(cfg.out)
    if (run / "last").exists():
        raise FileExistsError(f"--out {run}: already holds a predictor run; choose another")
    train_set, val_set, summary = open_mp_datasets(cfg.data, cfg.val_fraction, cfg.seed, cfg.goals)
    if len(train_set) == 0:
        raise ValueError(f"--data {cfg.data}: the training split has no examples")
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)
    encoder_state, full_state = None, None
    if cfg.init is not None and _is_predictor(cfg.init):
        init_model, _ = load_mp_predictor(_shipped_path(cfg.init, "mp_predictor"))
        cfg.model, full_state = init_model.cfg, init_model.state_dict()
    elif cfg.init is not None:
        cfg.model, encoder_state = _init_encoder(cfg.model, cfg.init)
    model = MPPredictor(cfg.model)
    if encoder_state is not None:
        model.encoder.load_state_dict(encoder_state)
    if full_state is not None:
        model.load_state_dict(full_state)
    n_points = train_set[0]["cloud"].shape[0]
    if n_points != cfg.model.encoder.num_points:
        raise ValueError(
            f"--data {cfg.data}: clouds have {n_points} points, the encoder takes "
            f"{cfg.model.encoder.num_points} (--model.encoder.num-points)"
        )
    model = model.to(device)
    run.mkdir(parents=True, exist_ok=True)
    save_resolved_config(run, cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, cfg.lr_step_epochs, gamma=cfg.lr_gamma)
    enc = cfg.model.encoder
    train_cache = GeometryCache(train_set, enc)
    n_val = len(val_set)
    val_idx = list(range(n_val))
    if cfg.max_val_examples is not None and n_val > cfg.max_val_examples:
        val_idx = np.unique(np.linspace(0, n_val - 1, cfg.max_val_examples).round()).tolist()
    val_cache = GeometryCache(Subset(val_set, [int(i) for i in val_idx]), enc)
    gen = torch.Generator().manual_seed(cfg.seed)
    loader = DataLoader(
        train_cache,
        batch_size=cfg.batch_size,
        shuffle=True,
        generator=gen,
        collate_fn=collate_pairs,
    )
    val_loader = DataLoader(val_cache, batch_size=cfg.batch_size, collate_fn=collate_pairs)
    info_base = {
        "role": PREDICTOR_ROLE,
        "model": "MPPredictor",
        "target": {
            "quantity": "softmax over the initial points of -d^2 / (2 sigma^2), d: distance "
            "to the manipulation point",
            "sigma_m": cfg.sigma,
        },
        "inputs": {"units": "m", "num_points": enc.num_points, "order": "(initial, goal)"},
        "outputs": "one logit per initial point; softmax over the points",
        "data": summary,
        "train_config": to_dict(cfg),
    }
    from tqdm import tqdm

    rows: list[dict[str, Any]] = []
    best = math.inf
    for epoch in range(cfg.epochs):
        t0 = time.perf_counter()
        lr = opt.param_groups[0]["lr"]
        n_steps = len(loader)
        if cfg.max_steps_per_epoch is not None:
            n_steps = min(n_steps, cfg.max_steps_per_epoch)
        bar = tqdm(total=n_steps, desc=f"epoch {epoch + 1}", disable=not cfg.progress, leave=False)
        ce_sum, kl_sum, seen = 0.0, 0.0, 0
        for step, batch in enumerate(loader):
            if step >= n_steps:
                break
            b = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in batch.items()}
            logits = model(b["cloud"], b["goal"], b["cloud_geometry"], b["goal_geometry"])
            target = soft_target(b["cloud"], _label_points(b), cfg.sigma)
            ce, kl = soft_cross_entropy(logits, target)
            loss = ce.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            value = float(loss.detach())
            if not math.isfinite(value):
                raise FloatingPointError(f"epoch {epoch + 1} step {step}: loss is {value}")
            ce_sum += float(ce.detach().sum())
            kl_sum += float(kl.detach().sum())
            seen += len(ce)
            bar.update(1)
        bar.close()
        sched.step()
        train = {"train_ce": ce_sum / max(seen, 1), "train_kl": kl_sum / max(seen, 1)}
        metrics = _validate(model, val_loader, cfg.sigma, device)
        row = {
            "epoch": epoch + 1,
            "lr": lr,
            **train,
            **{k: metrics.get(k, "") for k in CSV_FIELDS if k.startswith("val_")},
            "epoch_time_s": round(time.perf_counter() - t0, 3),
        }
        info = {**info_base, "epoch": epoch + 1, "metrics": {**train, **metrics}}
        score = metrics.get("val_argmax_error_mm", train["train_kl"])
        if score < best:
            best = score
            save_checkpoint(run / "best", model, info)
        save_checkpoint(run / "last", model, info)
        rows.append(row)
        _write_csv(run / "metrics.csv", rows)
        txt = ""
        if metrics:
            arg, rnd, near = (
                metrics[k]
                for k in ("val_argmax_error_mm", "val_random_baseline_mm", "val_nearest_point_mm")
            )
            txt = f" val grasp error {arg:.1f} mm (random {rnd:.1f}, nearest point {near:.1f})"
        print(
            f"epoch {epoch + 1}/{cfg.epochs}: train ce {train['train_ce']:.4f} "
            f"kl {train['train_kl']:.4f}{txt}",
            file=sys.stderr,
        )
    return run


def load_mp_predictor(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[MPPredictor, dict[str, Any]]:
    """(model, config.json) from a `train-mp-predictor` run or checkpoint folder.

    A folder with another role (a regressor, a servo model, ...) is refused by name.
    """
    from deformernet.training.checkpoint import (
        CONFIG_FILE,
        check_role,
        load_model_weights,
        read_checkpoint_config,
        resolve_run_dir,
    )

    directory = resolve_run_dir(path)
    config = read_checkpoint_config(directory, PREDICTOR_ROLE)
    check_role(config, PREDICTOR_ROLE, directory)
    try:
        arch = from_dict(MPPredictorConfig, config["architecture"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{directory / CONFIG_FILE}: bad architecture entry ({exc})") from exc
    model = MPPredictor(arch)
    load_model_weights(directory, model)
    return model.to(device).eval(), config


def main(argv: Sequence[str] | None = None) -> Path:
    """CLI entry (`deformernet train-mp-predictor ...`)."""
    cfg = parse_command(MPPredictorTrainConfig, argv, "train-mp-predictor")
    run = train_mp_predictor(cfg)
    print(f"wrote {run}/best, {run}/last, {run}/metrics.csv")
    return run


__all__ = [
    "MPPredictorTrainConfig",
    "load_mp_predictor",
    "main",
    "soft_cross_entropy",
    "soft_target",
    "train_mp_predictor",
]
