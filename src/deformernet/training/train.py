"""`deformernet train`: single-process or torchrun (DistributedDataParallel) training.

    deformernet train --data DATA --out RUN [--epochs 150] [--device cuda] [--resume]
    torchrun --nproc_per_node 2 -m deformernet.training.train --data DATA --out RUN

Loss: MSE on the tool displacement in millimetres (labels in metres x `label_scale`). Each epoch
ends with validation, a CSV row, TensorBoard scalars and two checkpoint folders: `last/`
(resumable: model, optimizer, scheduler, epoch) and `best/` (lowest validation MSE).
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import hashlib
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Subset

from deformernet.config import parse_command, save_json, save_resolved_config, to_dict
from deformernet.models.deformernet import DeformerNet
from deformernet.models.pointconv import CloudGeometry
from deformernet.training.checkpoint import (
    load_checkpoint,
    load_init_model,
    load_training_state,
    resolve_checkpoint_dir,
    save_checkpoint,
)
from deformernet.training.config import TrainConfig
from deformernet.training.precompute import GeometryCache, collate_pairs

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


@dataclass(frozen=True)
class _Dist:
    rank: int
    world: int
    local_rank: int
    local_world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def single_process(device: str = "cpu") -> _Dist:
    """The context of a plain one-process run (for `evaluate` outside training)."""
    return _Dist(0, 1, 0, 1, torch.device(device))


def _setup_distributed(cfg: TrainConfig) -> _Dist:
    """Join the torchrun job if there is one (gloo on the CPU, nccl on GPUs)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    device = torch.device(cfg.device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda: no CUDA device is available to torch")
        if world > 1 or device.index is None:
            device = torch.device("cuda", local_rank if world > 1 else torch.cuda.current_device())
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return _Dist(rank, world, local_rank, local_world, device)


def tune_malloc() -> bool:
    """Let glibc keep freed large buffers in its heap instead of unmapping them.

    Activation buffers of tens of MB are otherwise returned to the OS after each use and
    page-faulted in again by the next step. Process-wide; only the trainer and the benchmark
    call it. Returns whether it applied (glibc only).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    ok = libc.mallopt(m_mmap_threshold, 64 << 20) == 1
    ok = libc.mallopt(m_trim_threshold, 1 << 30) == 1 and ok
    return ok


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512-BF16 or AMX); Linux /proc only."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return True  # cannot tell: let the user decide
    return any(f in flags for f in ("avx512_bf16", "amx_bf16"))


def _open_data(cfg: TrainConfig) -> tuple[Dataset, Dataset, dict[str, Any]]:
    """The train/val split: `synthetic:N` (smoke tests) or a dataset folder via deformernet.data."""
    if cfg.data.startswith("synthetic:"):
        from deformernet.training.synthetic import SyntheticPairDataset

        try:
            n = int(cfg.data.split(":", 1)[1])
        except ValueError as exc:
            raise ValueError(f"--data {cfg.data}: expected synthetic:N with an integer N") from exc
        full = SyntheticPairDataset(n, seed=cfg.seed, num_points=cfg.model.encoder.num_points)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(cfg.seed)).tolist()
        n_val = int(round(cfg.val_fraction * n))
        if cfg.val_fraction > 0 and n > 1:
            n_val = min(max(n_val, 1), n - 1)
        train, val = Subset(full, order[n_val:]), Subset(full, order[:n_val])
        summary = {**full.summary(), "train_pairs": len(train), "val_pairs": len(val)}
        return train, val, summary
    from deformernet.data.dataset import open_pair_datasets  # lazy: the data layer is optional

    train, val, summary = open_pair_datasets(cfg.data, cfg.val_fraction, cfg.seed)
    summary = {**dict(summary), "train_pairs": len(train), "val_pairs": len(val)}
    return train, val, summary


def _slice_geometry(geom: CloudGeometry, sl: slice) -> CloudGeometry:
    return CloudGeometry(*(tuple(t[sl] for t in field) for field in geom))


def _to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in batch.items():
        if isinstance(value, CloudGeometry):
            out[key] = value.to(device)
        else:
            out[key] = value.to(device, non_blocking=True)
    return out


def _autocast(cfg: TrainConfig, device: torch.device) -> contextlib.AbstractContextManager[Any]:
    if not cfg.bf16:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def _param_digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, p in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _read_csv_rows(path: Path, max_epoch: int) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if r.get("epoch") and int(r["epoch"]) <= max_epoch]


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def train_step(
    model: torch.nn.Module,
    batch: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    cfg: TrainConfig,
    micro_batch: int,
    device: torch.device,
) -> float:
    """One optimizer step on a batch, in chunks of `micro_batch` with accumulated gradients.

    Every norm in the model is per sample, so chunking leaves the gradient unchanged (up to
    float summation order). Under DDP only the last chunk synchronises. Returns the batch MSE.
    """
    n = batch["cloud"].shape[0]
    optimizer.zero_grad(set_to_none=True)
    starts = list(range(0, n, micro_batch))
    total = torch.zeros((), dtype=torch.float64)
    for j, a in enumerate(starts):
        sl = slice(a, a + micro_batch)
        sync = j == len(starts) - 1 or not hasattr(model, "no_sync")
        ctx = contextlib.nullcontext() if sync else model.no_sync()  # type: ignore[operator]
        with ctx:
            with _autocast(cfg, device):
                pred = model(
                    batch["cloud"][sl],
                    batch["goal"][sl],
                    _slice_geometry(batch["cloud_geometry"], sl),
                    _slice_geometry(batch["goal_geometry"], sl),
                )
            target = batch["dx"][sl] * cfg.label_scale
            sse = (pred.float() - target).square().sum()
            (sse / (n * target.shape[-1])).backward()
        total += sse.detach().double().cpu()
    optimizer.step()
    return float(total) / (n * batch["dx"].shape[-1])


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
    on the same pairs: the yardstick for "the network learned something".
    """
    model.eval()
    sums = torch.zeros(6, dtype=torch.float64)
    mean = None if label_mean_mm is None else label_mean_mm.double().reshape(1, 3)
    for batch in loader:
        batch = _to_device(batch, ctx.device)
        with _autocast(cfg, ctx.device):
            pred = model(
                batch["cloud"], batch["goal"], batch["cloud_geometry"], batch["goal_geometry"]
            )
        target = batch["dx"] * cfg.label_scale
        err = (pred.float() - target).double().cpu()
        t = target.double().cpu()
        sums += torch.stack(
            [
                err.square().sum(),
                err.abs().sum(),
                err.norm(dim=-1).sum(),
                torch.tensor(float(err.shape[0]), dtype=torch.float64),
                t.square().sum(),
                (t - mean).square().sum() if mean is not None else torch.tensor(0.0).double(),
            ]
        )
    model.train()
    if ctx.world > 1:
        dist.all_reduce(sums)
    sse, sae, snorm, count, szero, smean = sums.tolist()
    if count == 0:
        return {}
    dims = 3.0 * count
    out = {
        "val_mse_mm2": sse / dims,
        "val_rmse_mm": math.sqrt(sse / dims),
        "val_mae_mm": sae / dims,
        "val_mean_error_mm": snorm / count,
        "val_zero_mse_mm2": szero / dims,
    }
    if mean is not None:
        out["val_mean_baseline_rmse_mm"] = math.sqrt(smean / dims)
        out["val_rmse_over_mean_baseline"] = out["val_rmse_mm"] / max(
            out["val_mean_baseline_rmse_mm"], 1e-12
        )
    return out


def _train_label_mean(summary: dict[str, Any], train_set: Dataset) -> torch.Tensor:
    """Mean training label (m): from the dataset's statistics when it has them, else computed."""
    stats = summary.get("label_stats", {}).get("train", {}) if isinstance(summary, dict) else {}
    if "mean" in stats:
        return torch.tensor(stats["mean"], dtype=torch.float64)
    total = torch.zeros(3, dtype=torch.float64)
    for i in range(len(train_set)):
        total += train_set[i]["dx"].double()
    return total / max(len(train_set), 1)


def run_training(cfg: TrainConfig) -> Path:
    """Train per `cfg`; returns the run folder (best/ and last/ checkpoints inside)."""
    ctx = _setup_distributed(cfg)
    try:
        return _run(cfg, ctx)
    finally:
        if ctx.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def _initial_model(cfg: TrainConfig) -> DeformerNet:
    """Weights to fine-tune from; the run adopts their architecture (saved in its config)."""
    model = load_init_model(str(cfg.init))
    cfg.model = model.cfg
    return model


def _run(cfg: TrainConfig, ctx: _Dist) -> Path:
    if cfg.batch_size % ctx.world:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by {ctx.world} processes")
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    elif ctx.world > 1 and ctx.device.type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // ctx.local_world))
    if cfg.tune_malloc and ctx.device.type == "cpu":
        tune_malloc()
    run_dir = Path(cfg.out)
    last_dir, best_dir = run_dir / "last", run_dir / "best"
    has_last = last_dir.is_dir() or (run_dir / ".last.old").is_dir()
    if cfg.resume and not has_last:
        raise FileNotFoundError(f"{run_dir}: no last/ checkpoint to resume from")
    if not cfg.resume and has_last:
        raise FileExistsError(
            f"{run_dir}: already holds a training run; pass --resume to continue it or choose "
            "another --out"
        )
    torch.manual_seed(cfg.seed)
    model = _initial_model(cfg) if cfg.init is not None else DeformerNet(cfg.model)
    if ctx.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        save_resolved_config(run_dir, cfg)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, cfg.lr_step_epochs, gamma=cfg.lr_gamma)
    start_epoch, global_step = 0, 0
    best: dict[str, Any] = {}
    if cfg.resume:
        last = resolve_checkpoint_dir(last_dir)
        loaded, config = load_checkpoint(last)
        if to_dict(loaded.cfg) != to_dict(cfg.model):
            raise ValueError(
                f"{last}: its architecture differs from this run's --model settings; resume "
                "with the settings the run started with (see resolved_config.json)"
            )
        model.load_state_dict(loaded.state_dict())
        state = load_training_state(last, optimizer)
        scheduler.load_state_dict(state["scheduler"])
        start_epoch = int(state["epoch"]) + 1
        global_step = int(state["global_step"])
        best = dict(state.get("best", {}))
    model.to(ctx.device)
    if cfg.bf16 and ctx.device.type == "cpu" and not cpu_has_native_bf16() and ctx.main:
        print(
            "deformernet train: warning: bf16 on a CPU without native bfloat16 (no avx512_bf16 "
            "or amx_bf16 in /proc/cpuinfo) is emulated and slower than float32"
        )
    if cfg.compile:
        reason = model.enable_compile()
        if reason is not None and ctx.main:
            print(f"deformernet train: compile unavailable, training eagerly: {reason}")
    for group_state in optimizer.state.values():  # moments follow the model's device
        for k, v in group_state.items():
            if isinstance(v, torch.Tensor) and k != "step":
                group_state[k] = v.to(ctx.device)

    train_set, val_set, data_summary = _open_data(cfg)
    if len(train_set) == 0:
        raise ValueError(f"--data {cfg.data}: the training split is empty")
    label_mean_mm = _train_label_mean(data_summary, train_set) * cfg.label_scale
    enc = cfg.model.encoder
    train_cache = GeometryCache(train_set, enc)
    val_shard = Subset(val_set, list(range(ctx.rank, len(val_set), ctx.world)))
    val_cache = GeometryCache(val_shard, enc)
    show = cfg.progress and ctx.main
    if cfg.precompute_geometry:
        train_cache.prefill(progress=show, desc="geometry (train)")
        val_cache.prefill(progress=show, desc="geometry (val)")
    per_rank = cfg.batch_size // ctx.world
    sampler = DistributedSampler(
        train_cache, num_replicas=ctx.world, rank=ctx.rank, shuffle=True, seed=cfg.seed
    )
    loader_kw: dict[str, Any] = {
        "collate_fn": collate_pairs,
        "num_workers": cfg.num_workers,
        "pin_memory": ctx.device.type == "cuda",
        "persistent_workers": cfg.num_workers > 0,
    }
    train_loader = DataLoader(train_cache, batch_size=per_rank, sampler=sampler, **loader_kw)
    val_loader = DataLoader(val_cache, batch_size=per_rank, shuffle=False, **loader_kw)
    micro = cfg.micro_batch or (8 if ctx.device.type == "cpu" else per_rank)

    net: torch.nn.Module = model
    if ctx.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        net = DistributedDataParallel(model, device_ids=ids)

    writer = None
    if ctx.main and cfg.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(log_dir=str(run_dir / "tensorboard"), purge_step=global_step)
    csv_path = run_dir / "metrics.csv"
    rows: list[dict[str, Any]] = _read_csv_rows(csv_path, start_epoch) if ctx.main else []
    info_base = {
        "labels": {
            "quantity": "tool displacement",
            "units": "mm",
            "scale_from_metres": cfg.label_scale,
        },
        "inputs": {"units": "m", "num_points": enc.num_points},
        "data": data_summary,
        "train_config": to_dict(cfg),
        "world_size": ctx.world,
    }

    from tqdm import tqdm

    model.train()
    for epoch in range(start_epoch, cfg.epochs):
        sampler.set_epoch(epoch)
        lr = optimizer.param_groups[0]["lr"]
        t0 = time.perf_counter()
        n_steps = len(train_loader)
        if cfg.max_steps_per_epoch is not None:
            n_steps = min(n_steps, cfg.max_steps_per_epoch)
        bar = tqdm(
            total=n_steps,
            desc=f"epoch {epoch + 1}/{cfg.epochs}",
            disable=not show,
            leave=False,
            dynamic_ncols=True,
        )
        loss_sum, seen = 0.0, 0
        for step, batch in enumerate(train_loader):
            if step >= n_steps:
                break
            batch = _to_device(batch, ctx.device)
            loss = train_step(net, batch, optimizer, cfg, micro, ctx.device)
            if not math.isfinite(loss):
                raise FloatingPointError(f"epoch {epoch + 1} step {step}: training loss is {loss}")
            bs = batch["cloud"].shape[0]
            loss_sum += loss * bs
            seen += bs
            global_step += 1
            if writer is not None:
                writer.add_scalar("train/step_mse_mm2", loss, global_step)
            bar.update(1)
            bar.set_postfix(mse_mm2=f"{loss:.3g}")
        bar.close()
        train_time = time.perf_counter() - t0
        scheduler.step()
        stats = torch.tensor([loss_sum, float(seen)], dtype=torch.float64)
        if ctx.world > 1:
            dist.all_reduce(stats)
        train_mse = float(stats[0] / max(stats[1], 1.0))
        metrics = evaluate(model, val_loader, cfg, ctx, label_mean_mm)
        epoch_time = time.perf_counter() - t0
        row = {
            "epoch": epoch + 1,
            "lr": lr,
            "train_mse_mm2": train_mse,
            **{k: metrics.get(k, "") for k in CSV_FIELDS if k.startswith("val_")},
            "epoch_time_s": round(epoch_time, 3),
            "train_samples_per_s": round(float(stats[1]) / max(train_time, 1e-9), 2),
        }
        score = metrics.get("val_mse_mm2", train_mse)  # no validation split: best on train
        improved = not best or score < best["score"]
        if improved:
            best = {
                "score": score,
                "epoch": epoch + 1,
                "metric": "val_mse_mm2" if metrics else "train_mse_mm2",
            }
        if ctx.main:
            info = {
                **info_base,
                "epoch": epoch + 1,
                "metrics": {"train_mse_mm2": train_mse, **metrics},
            }
            if improved:
                save_checkpoint(best_dir, model, info)
            save_checkpoint(
                last_dir,
                model,
                info,
                optimizer=optimizer,
                training_state={
                    "epoch": epoch,
                    "global_step": global_step,
                    "scheduler": scheduler.state_dict(),
                    "best": best,
                },
            )
            rows.append(row)
            _write_csv(csv_path, rows)
            if writer is not None:
                writer.add_scalar("train/epoch_mse_mm2", train_mse, epoch + 1)
                writer.add_scalar("train/lr", lr, epoch + 1)
                for k, v in metrics.items():
                    writer.add_scalar(f"val/{k.removeprefix('val_')}", v, epoch + 1)
                writer.flush()
            val_txt = f" val_rmse {metrics['val_rmse_mm']:.3g} mm" if metrics else ""
            tqdm.write(
                f"epoch {epoch + 1}/{cfg.epochs}: train_mse {train_mse:.4g} mm^2{val_txt} "
                f"({epoch_time:.1f} s, lr {lr:.2g})",
                file=sys.stderr,
            )
        if ctx.world > 1:
            dist.barrier()
    if writer is not None:
        writer.close()

    digest = _param_digest(model)
    digests = [digest]
    if ctx.world > 1:
        gathered: list[Any] = [None] * ctx.world
        dist.all_gather_object(gathered, digest)
        digests = [str(d) for d in gathered]
    if ctx.main:
        save_json(
            run_dir / "train_summary.json",
            {
                "epochs_completed": cfg.epochs,
                "resumed_from_epoch": start_epoch if cfg.resume else None,
                "best": best,
                "world_size": ctx.world,
                "rank_param_sha256": digests,
                "ranks_identical": len(set(digests)) == 1,
                "geometry_clouds_computed": train_cache.computed + val_cache.computed,
                "data": data_summary,
            },
        )
    if len(set(digests)) != 1:
        raise RuntimeError(f"DDP ranks ended with different weights: {digests}")
    return run_dir


def main_train(argv: Sequence[str] | None = None) -> Path:
    """CLI entry (`deformernet train ...`): parse `TrainConfig` with tyro and train."""
    return run_training(parse_command(TrainConfig, argv, "train"))


__all__ = [
    "TrainConfig",
    "evaluate",
    "main_train",
    "run_training",
    "single_process",
    "train_step",
    "tune_malloc",
]

if __name__ == "__main__":
    main_train()
