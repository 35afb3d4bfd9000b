"""The one training loop behind `deformernet train`, `train-mp-regressor` and `train-mp-predictor`.

What differs between the commands is the label, so each is a small `TrainTask` (in its own
module): how its datasets open, the model it builds, the loss of a batch, its validation
metrics, the checkpoint's `info` and the CSV columns. `run_task` does everything else once:
the run folder guard, seeding, Adam + StepLR, the geometry cache and loaders, micro-batched
optimizer steps (optionally under bf16 autocast, torch.compile, DDP under torchrun), resume,
TensorBoard, `metrics.csv`, `best/` and `last/` checkpoints, `train_summary.json` and the run's
provenance (command line, UTC times, hardware, data) in `resolved_config.json`.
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
from typing import Any, Protocol

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Subset

from deformernet.config import (
    command_line,
    hardware_description,
    load_json,
    save_json,
    save_resolved_config,
    utc_now,
    write_csv,
)
from deformernet.models.checkpoint import load_training_state, resolve_pretrained
from deformernet.models.pointconv import CloudGeometry
from deformernet.training.config import Compute, LoopOptions, Schedule
from deformernet.training.precompute import GeometryCache, GoalGroupedSampler, collate_pairs


@dataclass(frozen=True)
class Dist:
    """This process's place in the job: rank, world size, local rank/size and its device."""

    rank: int
    world: int
    local_rank: int
    local_world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def single_process(device: str = "cpu") -> Dist:
    """The context of a plain one-process run (for `evaluate` outside training)."""
    return Dist(0, 1, 0, 1, torch.device(device))


def setup_distributed(device_name: str) -> Dist:
    """Join the torchrun job if there is one (gloo on the CPU, nccl on GPUs)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    device = torch.device(device_name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda: no CUDA device is available to torch")
        if world > 1 or device.index is None:
            device = torch.device("cuda", local_rank if world > 1 else torch.cuda.current_device())
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Dist(rank, world, local_rank, local_world, device)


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


# -- small shared pieces ------------------------------------------------------------------------


def read_csv_rows(path: Path, max_epoch: int) -> list[dict[str, str]]:
    """A metrics CSV's rows up to `max_epoch` (what a resumed run keeps)."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if r.get("epoch") and int(r["epoch"]) <= max_epoch]


def slice_geometry(geom: CloudGeometry, sl: slice | Tensor) -> CloudGeometry:
    """Rows `sl` (a slice or an index tensor) of a batched CloudGeometry."""
    return CloudGeometry(*(tuple(t[sl] for t in field) for field in geom))


def slice_batch(batch: dict[str, Any], sl: slice) -> dict[str, Any]:
    """Rows `sl` of a collated batch (tensors and CloudGeometry)."""
    return {
        k: slice_geometry(v, sl) if isinstance(v, CloudGeometry) else v[sl]
        for k, v in batch.items()
    }


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """A collated batch on `device` (tensors non-blocking, CloudGeometry field by field)."""
    out: dict[str, Any] = {}
    for key, value in batch.items():
        if isinstance(value, CloudGeometry):
            out[key] = value.to(device)
        else:
            out[key] = value.to(device, non_blocking=True)
    return out


def autocast(enabled: bool, device: torch.device) -> contextlib.AbstractContextManager[Any]:
    """bfloat16 autocast on `device` when enabled, else a no-op context."""
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def param_digest(model: torch.nn.Module) -> str:
    """sha256 of the model's state (to check that DDP ranks ended identical)."""
    h = hashlib.sha256()
    for name, p in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def data_provenance(
    paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
) -> list[dict[str, Any]]:
    """Per data folder: its path, a hash of the config that generated it, its pair counts and
    the command that made it (from its meta.json, where recorded)."""
    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    out: list[dict[str, Any]] = []
    for p in items:
        entry: dict[str, Any] = {"path": str(p)}
        meta_path = Path(p) / "meta.json"
        if str(p).startswith("synthetic:") or not meta_path.is_file():
            out.append(entry)
            continue
        try:
            meta = load_json(meta_path)
        except ValueError:
            out.append(entry)
            continue
        config = meta.get("data_config", meta.get("config", {}))
        text = _canonical_json(config)
        entry["config_sha256"] = hashlib.sha256(text.encode()).hexdigest()[:16]
        counts = meta.get("counts", {})
        entry["pairs"] = counts.get("pairs")
        entry["trajectories"] = counts.get("trajectories")
        runs = meta.get("runs") or []
        commands = [r["command"] for r in runs if isinstance(r, dict) and r.get("command")]
        entry["command"] = commands[-1] if commands else None
        out.append(entry)
    return out


def _canonical_json(obj: Any) -> str:
    """Canonical JSON text (sorted keys) for hashing."""
    import json

    return json.dumps(obj, sort_keys=True, default=str)


# -- the task interface ----------------------------------------------------------------------------


class TrainerConfig(Protocol):
    """What the loop reads of a trainer's config (`training.config`): the data, the run
    folder, the model's architecture, its `Schedule` and its `Compute`."""

    data: Any
    out: Path
    model: Any
    schedule: Schedule
    compute: Compute


class TrainTask:
    """One label's part of training; `run_task` calls these hooks and does the rest.

    Subclasses set the class attributes and implement the methods that raise here. `cfg` is
    the command's config dataclass (a `TrainerConfig`): the loop reads its data, out, model,
    `schedule` (epochs, batch_size, lr, lr_step_epochs, lr_gamma, val_fraction, seed,
    max_steps_per_epoch) and `compute` (device, threads, progress), and through the task its
    `options` (`LoopOptions`: weight_decay, bf16, compile, micro_batch, num_workers,
    precompute_geometry, pairs_per_goal, resume, tensorboard, tune_malloc; only `deformernet
    train` offers them, the other tasks run with the defaults) and `max_val_examples`.
    """

    command: str = ""
    """the CLI command, for provenance and messages (`train`, `train-mp-regressor`, ...)"""
    title: str = ""
    """what the run is called in messages (`regressor`, `predictor`)"""
    csv_fields: tuple[str, ...] = ()
    score_key: str = ""
    """validation metric that picks best/ (lower is better)"""
    fallback_key: str = ""
    """training metric used instead when there is no validation split"""
    distributed: bool = False
    """whether torchrun/DDP is supported (DistributedSampler); else a seeded shuffle"""
    resumable: bool = False
    """whether last/ keeps the optimizer and schedule for `--resume`"""

    def __init__(self, cfg: TrainerConfig) -> None:
        self.cfg = cfg

    @property
    def options(self) -> LoopOptions:
        """The loop's switches: the defaults, unless the command offers them."""
        return LoopOptions()

    @property
    def max_val_examples(self) -> int | None:
        """Validation uses at most this many examples (evenly spaced); None: all of them."""
        return None

    def build_model(self) -> torch.nn.Module:
        """The model to train, initialised (global RNG seeded just before); may set cfg.model."""
        raise NotImplementedError

    def open_data(self) -> tuple[Dataset, Dataset, dict[str, Any]]:
        """(train, val, summary) of the run's data."""
        raise NotImplementedError

    def check_data(self, train_set: Dataset) -> None:
        """Raise ValueError when the data does not fit the model (called before the run folder)."""

    def prepare(self, train_set: Dataset, summary: dict[str, Any]) -> None:
        """Compute what validation needs from the training split (label means, ...)."""

    def forward(self, model: torch.nn.Module, batch: dict[str, Any]) -> Tensor:
        """The model's output on a batch (runs under autocast when bf16 is on)."""
        return model(batch["cloud"], batch["goal"], batch["cloud_geometry"], batch["goal_geometry"])

    def loss(self, out: Tensor, batch: dict[str, Any], n: int) -> tuple[Tensor, dict[str, Tensor]]:
        """(objective, sums) for a chunk of a batch of `n` examples.

        The objective is the chunk's share of the batch-mean loss (backpropagated); `sums` are
        detached per-chunk statistics, added over the chunks of a step and passed to
        `step_sums`.
        """
        raise NotImplementedError

    def step_sums(self, sums: dict[str, Tensor], n: int) -> dict[str, float]:
        """One step's contribution to the epoch's training metrics (sums over examples)."""
        raise NotImplementedError

    def validate(self, model: torch.nn.Module, loader: DataLoader, ctx: Dist) -> dict[str, float]:
        """Validation metrics (empty without a validation split)."""
        raise NotImplementedError

    def info(self, summary: dict[str, Any], ctx: Dist) -> dict[str, Any]:
        """The checkpoint config.json's entries besides epoch, metrics and provenance."""
        raise NotImplementedError

    def micro_batch(self, device: torch.device, per_rank: int) -> int:
        """Examples per forward/backward chunk: default the whole per-process batch."""
        return self.options.micro_batch or per_rank

    def load_resume_weights(self, model: torch.nn.Module, last: Path) -> None:
        """Load the weights of `last/` into `model` (resumable tasks)."""
        raise NotImplementedError

    def message(self, epoch: int, train: dict[str, float], metrics: dict[str, float]) -> str:
        """The end-of-epoch line printed to stderr (after `epoch E/N: `)."""
        return " ".join(f"{k} {v:.4g}" for k, v in {**train, **metrics}.items())


# -- the loop --------------------------------------------------------------------------------------


def optimizer_step(
    model: torch.nn.Module,
    batch: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    task: TrainTask,
    micro_batch: int,
    device: torch.device,
    bf16: bool = False,
) -> dict[str, Tensor]:
    """One optimizer step on a batch, in chunks of `micro_batch` with accumulated gradients.

    Every norm in the models is per sample, so chunking leaves the gradient unchanged (up to
    float summation order). Under DDP only the last chunk synchronises. Returns the task's
    statistics summed over the chunks (float64, CPU).
    """
    n = batch["cloud"].shape[0]
    optimizer.zero_grad(set_to_none=True)
    starts = list(range(0, n, micro_batch))
    total: dict[str, Tensor] = {}
    for j, a in enumerate(starts):
        chunk = batch if len(starts) == 1 else slice_batch(batch, slice(a, a + micro_batch))
        sync = j == len(starts) - 1 or not hasattr(model, "no_sync")
        ctx = contextlib.nullcontext() if sync else model.no_sync()  # type: ignore[operator]
        with ctx:
            with autocast(bf16, device):
                out = task.forward(model, chunk)
            objective, sums = task.loss(out, chunk, n)
            objective.backward()
        for k, v in sums.items():
            total[k] = total.get(k, torch.zeros((), dtype=torch.float64)) + v.double().cpu()
    optimizer.step()
    return total


class Provenance:
    """How and where a run ran: command, UTC start/end, wall hours, hardware, world size, data."""

    def __init__(self, command: str, ctx: Dist, data: Any, previous: dict[str, Any] | None):
        self.t0 = time.perf_counter()
        self.record: dict[str, Any] = {
            "command": command,
            "started_utc": utc_now(),
            "finished_utc": None,
            "wall_hours": 0.0,
            "hardware": {**hardware_description(), "device": str(ctx.device)},
            "world_size": ctx.world,
            "data": data_provenance(data),
        }
        if previous:  # a resumed run keeps the sessions before it
            earlier = list(previous.get("earlier_sessions", []))
            earlier.append({k: v for k, v in previous.items() if k != "earlier_sessions"})
            self.record["earlier_sessions"] = earlier

    def now(self, finished: bool = False) -> dict[str, Any]:
        """The record as of now (`finished`: stamp the end time)."""
        self.record["wall_hours"] = round((time.perf_counter() - self.t0) / 3600.0, 6)
        if finished:
            self.record["finished_utc"] = utc_now()
        return dict(self.record)


def previous_provenance(run_dir: Path) -> dict[str, Any] | None:
    """The provenance a run folder recorded (what a resumed run keeps of its earlier runs)."""
    path = run_dir / "resolved_config.json"
    prov = load_json(path).get("provenance") if path.is_file() else None
    return prov if isinstance(prov, dict) else None


def guard_run_dir(run_dir: Path, resume: bool, title: str, resumable: bool = True) -> bool:
    """Refuse to overwrite a run (or to resume a missing one); returns whether resuming.

    Every trainer calls this before it writes: a run folder with a `last/` (or the `.last.old`
    a crash between renames leaves) is continued only with --resume."""
    has_last = (run_dir / "last").is_dir() or (run_dir / ".last.old").is_dir()
    if not resumable:
        if (run_dir / "last").exists():
            raise FileExistsError(
                f"--out {run_dir}: already holds a {title} run; choose another --out"
            )
        return False
    if resume and not has_last:
        raise FileNotFoundError(f"{run_dir}: no last/ checkpoint to resume from")
    if not resume and has_last:
        raise FileExistsError(
            f"{run_dir}: already holds a training run; pass --resume to continue it or choose "
            "another --out"
        )
    return resume


def _val_indices(n_val: int, max_examples: int | None, ctx: Dist) -> list[int]:
    """Validation examples of this process: evenly spaced up to `max_examples`, then sharded."""
    idx = list(range(n_val))
    if max_examples is not None and n_val > max_examples:
        idx = [int(i) for i in np.unique(np.linspace(0, n_val - 1, max_examples).round())]
    return idx[ctx.rank :: ctx.world]


def run_task(task: TrainTask, command: str | None = None) -> Path:
    """Train `task` per its config (joining a torchrun job when there is one); returns the run
    folder. `command`: the command line to record (default: this process's sys.argv)."""
    ctx = setup_distributed(task.cfg.compute.device)
    try:
        if ctx.world > 1 and not task.distributed:
            raise RuntimeError(
                f"deformernet {task.command}: torchrun is supported by `deformernet train` only"
            )
        return _run(task, ctx, command)
    finally:
        if ctx.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def _run(task: TrainTask, ctx: Dist, command: str | None) -> Path:
    cfg, sch, opts = task.cfg, task.cfg.schedule, task.options
    if sch.batch_size % ctx.world:
        raise ValueError(f"batch_size {sch.batch_size} is not divisible by {ctx.world} processes")
    if cfg.compute.threads is not None:
        torch.set_num_threads(cfg.compute.threads)
    elif ctx.world > 1 and ctx.device.type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // ctx.local_world))
    if opts.tune_malloc and ctx.device.type == "cpu":
        tune_malloc()
    run_dir = Path(cfg.out)
    last_dir, best_dir = run_dir / "last", run_dir / "best"
    resume = guard_run_dir(run_dir, opts.resume, task.title, task.resumable)
    bf16 = opts.bf16

    torch.manual_seed(sch.seed)
    model = task.build_model()
    train_set, val_set, data_summary = task.open_data()
    if len(train_set) == 0:
        raise ValueError(f"--data {cfg.data}: the training split is empty")
    task.check_data(train_set)

    if command is None:
        command = command_line(task.command, None)
    previous = previous_provenance(run_dir) if resume else None
    prov = Provenance(command, ctx, cfg.data, previous)
    if ctx.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        save_resolved_config(run_dir, cfg, prov.now())
    optimizer = torch.optim.Adam(model.parameters(), lr=sch.lr, weight_decay=opts.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, sch.lr_step_epochs, gamma=sch.lr_gamma)
    start_epoch, global_step = 0, 0
    best: dict[str, Any] = {}
    if resume:
        last = resolve_pretrained(last_dir)
        task.load_resume_weights(model, last)
        state = load_training_state(last, optimizer)
        scheduler.load_state_dict(state["scheduler"])
        start_epoch = int(state["epoch"]) + 1
        global_step = int(state["global_step"])
        best = dict(state.get("best", {}))
    model.to(ctx.device)
    if bf16 and ctx.device.type == "cpu" and not cpu_has_native_bf16() and ctx.main:
        print(
            f"deformernet {task.command}: warning: bf16 on a CPU without native bfloat16 (no "
            "avx512_bf16 or amx_bf16 in /proc/cpuinfo) is emulated and slower than float32"
        )
    if opts.compile:
        reason = model.enable_compile()  # type: ignore[operator]
        if reason is not None and ctx.main:
            print(f"deformernet {task.command}: compile unavailable, training eagerly: {reason}")
    for group_state in optimizer.state.values():  # moments follow the model's device
        for k, v in group_state.items():
            if isinstance(v, torch.Tensor) and k != "step":
                group_state[k] = v.to(ctx.device)

    task.prepare(train_set, data_summary)
    enc = cfg.model.encoder
    train_cache = GeometryCache(train_set, enc)
    val_idx = _val_indices(len(val_set), task.max_val_examples, ctx)
    val_cache = GeometryCache(Subset(val_set, val_idx), enc)
    show = cfg.compute.progress and ctx.main
    if opts.precompute_geometry:
        train_cache.prefill(progress=show, desc="geometry (train)")
        val_cache.prefill(progress=show, desc="geometry (val)")
    per_rank = sch.batch_size // ctx.world
    workers = opts.num_workers
    loader_kw: dict[str, Any] = {
        "collate_fn": collate_pairs,
        "num_workers": workers,
        "pin_memory": ctx.device.type == "cuda",
        "persistent_workers": workers > 0,
    }
    sampler: GoalGroupedSampler | DistributedSampler | None = None
    if opts.pairs_per_goal > 1:
        sampler = GoalGroupedSampler(
            train_cache.goal_keys(), opts.pairs_per_goal, per_rank, sch.seed, ctx.rank, ctx.world
        )
        train_loader = DataLoader(train_cache, batch_size=per_rank, sampler=sampler, **loader_kw)
    elif task.distributed:
        sampler = DistributedSampler(
            train_cache, num_replicas=ctx.world, rank=ctx.rank, shuffle=True, seed=sch.seed
        )
        train_loader = DataLoader(train_cache, batch_size=per_rank, sampler=sampler, **loader_kw)
    else:
        gen = torch.Generator().manual_seed(sch.seed)
        train_loader = DataLoader(
            train_cache, batch_size=per_rank, shuffle=True, generator=gen, **loader_kw
        )
    val_loader = DataLoader(val_cache, batch_size=per_rank, shuffle=False, **loader_kw)
    micro = task.micro_batch(ctx.device, per_rank)

    net: torch.nn.Module = model
    if ctx.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        net = DistributedDataParallel(model, device_ids=ids)

    writer = None
    if ctx.main and opts.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(log_dir=str(run_dir / "tensorboard"), purge_step=global_step)
    csv_path = run_dir / "metrics.csv"
    rows: list[dict[str, Any]] = read_csv_rows(csv_path, start_epoch) if ctx.main else []
    info_base = task.info(data_summary, ctx)

    from tqdm import tqdm

    model.train()
    for epoch in range(start_epoch, sch.epochs):
        if sampler is not None:
            sampler.set_epoch(epoch)
        lr = optimizer.param_groups[0]["lr"]
        t0 = time.perf_counter()
        n_steps = len(train_loader)
        if sch.max_steps_per_epoch is not None:
            n_steps = min(n_steps, sch.max_steps_per_epoch)
        bar = tqdm(
            total=n_steps,
            desc=f"epoch {epoch + 1}/{sch.epochs}",
            disable=not show,
            leave=False,
            dynamic_ncols=True,
        )
        sums: dict[str, float] = {}
        seen = 0
        for step, batch in enumerate(train_loader):
            if step >= n_steps:
                break
            batch = to_device(batch, ctx.device)
            raw = optimizer_step(net, batch, optimizer, task, micro, ctx.device, bf16)
            bs = batch["cloud"].shape[0]
            step_sums = task.step_sums(raw, bs)
            bad = {k: v for k, v in step_sums.items() if not math.isfinite(v)}
            if bad:
                raise FloatingPointError(f"epoch {epoch + 1} step {step}: training loss {bad}")
            for k, v in step_sums.items():
                sums[k] = sums.get(k, 0.0) + v
            seen += bs
            global_step += 1
            first = next(iter(step_sums))
            if writer is not None:
                name = first.removeprefix("train_")
                writer.add_scalar(f"train/step_{name}", step_sums[first] / bs, global_step)
            bar.update(1)
            bar.set_postfix({first.removeprefix("train_"): f"{step_sums[first] / bs:.3g}"})
        bar.close()
        train_time = time.perf_counter() - t0
        scheduler.step()
        keys = list(sums) or [task.fallback_key]
        stats = torch.tensor([*(sums.get(k, 0.0) for k in keys), float(seen)], dtype=torch.float64)
        if ctx.world > 1:
            dist.all_reduce(stats)
        train = {k: float(stats[i] / max(stats[-1], 1.0)) for i, k in enumerate(keys)}
        metrics = task.validate(model, val_loader, ctx)
        epoch_time = time.perf_counter() - t0
        row = {
            "epoch": epoch + 1,
            "lr": lr,
            **train,
            **{k: metrics.get(k, "") for k in task.csv_fields if k.startswith("val_")},
            "epoch_time_s": round(epoch_time, 3),
            "train_samples_per_s": round(float(stats[-1]) / max(train_time, 1e-9), 2),
        }
        score = metrics.get(task.score_key, train[task.fallback_key])
        improved = not best or score < best["score"]
        if improved:
            best = {
                "score": score,
                "epoch": epoch + 1,
                "metric": task.score_key if metrics else task.fallback_key,
            }
        if ctx.main:
            info = {
                **info_base,
                "epoch": epoch + 1,
                "metrics": {**train, **metrics},
                "provenance": prov.now(),
            }
            if improved:
                model.save_pretrained(best_dir, info)
            if task.resumable:
                model.save_pretrained(
                    last_dir,
                    info,
                    optimizer=optimizer,
                    training_state={
                        "epoch": epoch,
                        "global_step": global_step,
                        "scheduler": scheduler.state_dict(),
                        "best": best,
                    },
                )
            else:
                model.save_pretrained(last_dir, info)
            rows.append(row)
            write_csv(csv_path, rows, task.csv_fields)
            if writer is not None:
                for k, v in train.items():
                    writer.add_scalar(f"train/epoch_{k.removeprefix('train_')}", v, epoch + 1)
                writer.add_scalar("train/lr", lr, epoch + 1)
                for k, v in metrics.items():
                    writer.add_scalar(f"val/{k.removeprefix('val_')}", v, epoch + 1)
                writer.flush()
            tqdm.write(
                f"epoch {epoch + 1}/{sch.epochs}: {task.message(epoch, train, metrics)} "
                f"({epoch_time:.1f} s, lr {lr:.2g})",
                file=sys.stderr,
            )
        if ctx.world > 1:
            dist.barrier()
    if writer is not None:
        writer.close()

    digest = param_digest(model)
    digests = [digest]
    if ctx.world > 1:
        gathered: list[Any] = [None] * ctx.world
        dist.all_gather_object(gathered, digest)
        digests = [str(d) for d in gathered]
    if ctx.main:
        final = prov.now(finished=True)
        save_resolved_config(run_dir, cfg, final)
        save_json(
            run_dir / "train_summary.json",
            {
                "epochs_completed": sch.epochs,
                "resumed_from_epoch": start_epoch if resume else None,
                "best": best,
                "world_size": ctx.world,
                "rank_param_sha256": digests,
                "ranks_identical": len(set(digests)) == 1,
                "geometry_clouds_computed": train_cache.computed + val_cache.computed,
                "data": data_summary,
                "provenance": final,
            },
        )
    if len(set(digests)) != 1:
        raise RuntimeError(f"DDP ranks ended with different weights: {digests}")
    return run_dir


__all__ = [
    "Dist",
    "Provenance",
    "TrainTask",
    "cpu_has_native_bf16",
    "guard_run_dir",
    "previous_provenance",
    "optimizer_step",
    "read_csv_rows",
    "run_task",
    "setup_distributed",
    "single_process",
    "to_device",
    "tune_malloc",
]
