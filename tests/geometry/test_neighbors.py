"""Pairwise squared distances and the KD-tree kNN used by the encoder's geometry."""

from __future__ import annotations

import numpy as np
import pytest

from deformernet.geometry import neighbors
from deformernet.geometry.neighbors import knn_indices, pairwise_sq_distances


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_pairwise_matches_the_formula_with_and_without_numba(dtype, monkeypatch) -> None:
    p = np.random.default_rng(0).uniform(-0.1, 0.1, (300, 3)).astype(dtype)
    got = pairwise_sq_distances(p)
    assert got.dtype == dtype and got.shape == (300, 300)
    assert np.array_equal(got, got.T) and not np.diag(got).any()
    ref = ((p[None] - p[:, None]).astype(np.float64) ** 2).sum(-1)
    np.testing.assert_allclose(got, ref, rtol=1e-6 if dtype == np.float32 else 1e-14, atol=1e-12)
    monkeypatch.setattr(neighbors, "_numba_pairwise", lambda: None)  # the numpy fallback
    assert np.array_equal(pairwise_sq_distances(p), got)


def test_knn_is_exact_and_sorted_by_index() -> None:
    rng = np.random.default_rng(1)
    p = rng.normal(size=(500, 3))
    q = p[rng.choice(500, 40, replace=False)]
    got = knn_indices(p, q, 16)
    d = ((q[:, None] - p[None]) ** 2).sum(-1)
    ref = np.sort(np.argsort(d, axis=1)[:, :16], axis=1)
    assert np.array_equal(got, ref)
    assert np.array_equal(knn_indices(p, q, 500), np.tile(np.arange(500), (40, 1)))


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="points"):
        pairwise_sq_distances(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="k: must be in 1..4"):
        knn_indices(np.zeros((4, 3)), np.zeros((1, 3)), 5)
