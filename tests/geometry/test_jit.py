"""`geometry.jit.numba_kernel`: build once, None without numba."""

from __future__ import annotations

import builtins

import pytest

from deformernet.geometry.jit import numba_kernel


def test_the_builder_runs_once_and_is_cached() -> None:
    pytest.importorskip("numba")
    calls = []

    @numba_kernel
    def build(numba):  # type: ignore[no-untyped-def]
        calls.append(numba)
        return "kernel"

    assert build() == "kernel" and build() == "kernel"
    assert len(calls) == 1 and calls[0].__name__ == "numba"


def test_without_numba_the_answer_is_none(monkeypatch) -> None:
    real_import = builtins.__import__

    def no_numba(name, *args, **kwargs):  # type: ignore[no-untyped-def]
        if name == "numba":
            raise ImportError("no numba here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_numba)

    @numba_kernel
    def build(numba):  # type: ignore[no-untyped-def]
        raise AssertionError("not called without numba")

    assert build() is None
