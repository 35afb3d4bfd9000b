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


@pytest.mark.skipif(neighbors._pykdtree() is None, reason="needs pykdtree (the fast extra)")
def test_pykdtree_and_scipy_give_the_same_neighbours(monkeypatch) -> None:
    rng = np.random.default_rng(2)
    for n, q, k, scale in ((1024, 512, 32, (0.2, 0.1, 0.05)), (512, 128, 64, (0.1, 0.1, 0.1))):
        p = rng.uniform(0, 1, (n, 3)) * scale
        queries = p[np.sort(rng.choice(n, q, replace=False))]
        fast = knn_indices(p, queries, k)
        with monkeypatch.context() as m:
            m.setattr(neighbors, "_pykdtree", lambda: None)  # scipy's cKDTree
            assert np.array_equal(knn_indices(p, queries, k), fast)
    # duplicate points: either copy may be kept, the coordinates are the same
    p = np.repeat(rng.normal(size=(100, 3)), 2, axis=0)
    fast = knn_indices(p, p[:10], 6)
    monkeypatch.setattr(neighbors, "_pykdtree", lambda: None)
    assert np.array_equal(np.sort(p[fast], axis=1), np.sort(p[knn_indices(p, p[:10], 6)], axis=1))


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="points"):
        pairwise_sq_distances(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="k: must be in 1..4"):
        knn_indices(np.zeros((4, 3)), np.zeros((1, 3)), 5)
