"""Shared by the benchmarks (not one itself): median wall times of repeated calls."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Mapping
from typing import TypeVar

K = TypeVar("K")


def median_ms(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median ms of `repeats` calls of `fn` after `warmup` untimed ones (the median resists
    other jobs' bursts)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def alternated_block_medians(
    variants: Mapping[K, Callable[[], object]],
    blocks: int,
    calls: int = 10,
    setup: Callable[[K], object] | None = None,
) -> dict[K, float]:
    """Median ms per call of each variant, timed in blocks of `calls` calls (after one untimed
    call), the variants' blocks alternated `blocks` times so that all see the same load.
    `setup(key)`, if given, runs before each of that variant's blocks (untimed)."""
    times: dict[K, list[float]] = {key: [] for key in variants}
    for _ in range(blocks):
        for key, fn in variants.items():
            if setup is not None:
                setup(key)
            fn()
            for _ in range(calls):
                t0 = time.perf_counter()
                fn()
                times[key].append(1e3 * (time.perf_counter() - t0))
    return {key: statistics.median(v) for key, v in times.items()}
