"""Shared by the benchmarks (not one itself): the batch-1 network step with the fused inference
kernel and with the tensor path, alternated in blocks so that both see the same load."""

from __future__ import annotations

import statistics
import time

from deformernet.models.pointconv import PointConvSetAbstraction


def fused_and_tensor_ms(policy, cloud, blocks: int = 5, calls: int = 10) -> dict[bool, float]:  # type: ignore[no-untyped-def]
    """Median ms of `policy.predict(cloud)`: True with the fused kernel, False without."""
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(blocks):
        for fused in (True, False):
            PointConvSetAbstraction.fused_inference = fused
            policy.predict(cloud)
            for _ in range(calls):
                t0 = time.perf_counter()
                policy.predict(cloud)
                times[fused].append(1e3 * (time.perf_counter() - t0))
    PointConvSetAbstraction.fused_inference = True
    return {k: statistics.median(v) for k, v in times.items()}
