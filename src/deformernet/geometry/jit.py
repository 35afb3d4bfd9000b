"""Optional numba kernels, compiled on first use.

numba is the optional `fast` extra: every kernel has a numpy/torch path that gives the same
result without it. `numba_kernel` wraps a builder `build(numba) -> kernel` so the import, the
compilation (cached on disk by numba when the package folder is writable) and the "numba is
missing" answer (None) happen once, on the first call.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from types import ModuleType
from typing import TypeVar

K = TypeVar("K")


def numba_kernel(build: Callable[[ModuleType], K]) -> Callable[[], K | None]:
    """Decorator: the wrapped builder runs once with the numba module; None without numba."""
    cache: dict[str, K | None] = {}

    @functools.wraps(build)
    def get() -> K | None:
        if "kernel" not in cache:
            try:
                import numba
            except ImportError:
                cache["kernel"] = None
            else:
                cache["kernel"] = build(numba)
        return cache["kernel"]

    return get


__all__ = ["numba_kernel"]
