"""Shared by the benchmarks (not one itself): what machine a figure was measured on.

The project's VMs all report "AMD EPYC" as their model name while differing by 2-4x in speed
(docs/performance.md), so each benchmark's JSON carries the CPU's family and model
numbers, its widest vector extension, and two rates measured on the spot: a large fp32 matrix
product (the arithmetic peak torch reaches here, with 1 thread and with torch's thread count)
and a plain Python loop (what the scalar code, e.g. the controller, runs at).
"""

from __future__ import annotations

import os
import platform

import torch

from _timing import median_ms


def _cpuinfo() -> dict[str, str]:
    """The first processor's fields of /proc/cpuinfo (empty where there is none)."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    return fields


def sgemm_gflops(n: int = 1024, repeats: int = 10) -> float:
    """fp32 GFLOP/s of an n x n x n matrix product at torch's current thread count."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / (median_ms(lambda: a @ b, repeats) / 1e3) / 1e9


def python_mloops_per_s(n: int = 200_000, repeats: int = 5) -> float:
    """Millions of iterations per second of a small scalar Python loop (float arithmetic)."""

    def loop() -> float:
        acc = 0.0
        for i in range(n):
            acc += i * 0.5
        return acc

    return n / (median_ms(loop, repeats) / 1e3) / 1e6


def machine() -> dict[str, object]:
    """The CPU and its measured rates (about 1 s), for a benchmark's JSON."""
    info = _cpuinfo()
    flags = set(info.get("flags", "").split())
    simd = next((f for f in ("avx512f", "avx2", "avx", "sse4_2", "neon") if f in flags), "")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = sgemm_gflops()
    finally:
        torch.set_num_threads(threads)
    return {
        "cpu_model": info.get("model name") or platform.processor() or platform.machine(),
        "cpu_family": info.get("cpu family", ""),
        "cpu_model_number": info.get("model", ""),
        "simd": simd,
        "cpu_count": os.cpu_count(),
        "torch_threads": threads,
        "sgemm_gflops_1thread": round(one, 1),
        "sgemm_gflops": round(sgemm_gflops() if threads > 1 else one, 1),
        "python_mloops_per_s": round(python_mloops_per_s(), 2),
        "loadavg_1min": round(os.getloadavg()[0], 2),
    }
