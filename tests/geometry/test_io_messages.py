"""Cloud files that are not what their name says get one line naming the cause, no warning."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

from deformernet.geometry.io import read_cloud


def _ascii_ply(path, rows, kind="float"):
    head = ["ply", "format ascii 1.0", f"element vertex {len(rows)}"]
    head += [f"property {kind} {k}" for k in "xyz"] + ["end_header"]
    path.write_text("\n".join(head + [" ".join(r) for r in rows]) + "\n")
    return path


def test_a_float32_ply_with_1e40_says_the_value_does_not_fit_without_a_warning(tmp_path):
    rows = [["1e40", "0", "0"]] + [[f"{0.001 * i}", "0.01", "0.02"] for i in range(99)]
    path = _ascii_ply(tmp_path / "big.ply", rows)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a leaked RuntimeWarning fails the test
        with pytest.raises(ValueError, match=r"big.ply: a value does not fit .* metres"):
            read_cloud(path)


def test_random_bytes_named_npz_are_not_called_pickled_data(tmp_path):
    path = tmp_path / "noise.npz"
    path.write_bytes(b"\x00\x01" + os.urandom(4094))  # never starts like a zip or .npy
    with pytest.raises(ValueError) as info:
        read_cloud(path)
    text = str(info.value)
    assert "not an NPZ archive" in text and "pickle" not in text, text


def test_a_npy_file_named_npz_says_so(tmp_path):
    path = tmp_path / "one.npz"
    with open(path, "wb") as f:
        np.save(f, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="a single .npy array"):
        read_cloud(path)
