"""Shared by the benchmarks (not one itself): training throughput and matrix-product FLOPs."""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from torch.utils.flop_counter import FlopCounterMode

from deformernet.training.train import train_step


def train_samples_per_s(model, batches, cfg, micro: int, steps: int) -> float:  # type: ignore[no-untyped-def]
    """Samples per second over `steps` optimizer steps (fresh Adam, one warm-up step first),
    cycling over `batches` (collated batches of precomputed geometry)."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    cpu = torch.device("cpu")
    train_step(model, batches[-1], opt, cfg, micro, cpu)  # warm-up
    samples = 0
    t0 = time.perf_counter()
    for i in range(steps):
        batch = batches[i % len(batches)]
        train_step(model, batch, opt, cfg, micro, cpu)
        samples += batch["cloud"].shape[0]
    return samples / (time.perf_counter() - t0)


def matmul_flops(fn: Callable[[], object]) -> int:
    """Matrix-product FLOPs of one call of `fn` (torch's FlopCounterMode: matmul, bmm, addmm,
    baddbmm, conv; backward included when `fn` runs it)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())
