"""Shared by the benchmarks (not one itself): the batch-1 network step with the fused inference
kernel and with the tensor path, alternated in blocks so that both see the same load."""

from __future__ import annotations

from _timing import alternated_block_medians
from deformernet.models.pointconv import PointConvSetAbstraction


def _use_fused(fused: bool) -> None:
    PointConvSetAbstraction.fused_inference = fused


def fused_and_tensor_ms(policy, cloud, blocks: int = 5, calls: int = 10) -> dict[bool, float]:  # type: ignore[no-untyped-def]
    """Median ms of `policy.predict(cloud)`: True with the fused kernel, False without."""
    step = lambda: policy.predict(cloud)  # noqa: E731
    try:
        return alternated_block_medians({True: step, False: step}, blocks, calls, _use_fused)
    finally:
        _use_fused(True)
