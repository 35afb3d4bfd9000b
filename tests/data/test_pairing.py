"""Pairing a trajectory's checkpoints: with the final one, or with every later one."""

from __future__ import annotations

import numpy as np
import pytest

from deformernet.data.dataset import TrajectoryStore, open_pair_datasets
from deformernet.data.format import pair_labels


def _trajectory_of_rows(chunk) -> dict[int, int]:
    return {
        int(r): int(t)
        for t, s, c in zip(chunk.traj_index, chunk.traj_start, chunk.traj_count, strict=True)
        for r in range(s, s + c)
    }


def test_later_pairing_pairs_each_checkpoint_with_every_later_one_of_its_trajectory(
    tiny_box_data,
):
    store = TrajectoryStore(tiny_box_data)
    for chunk in store.chunks:
        rows, dx = pair_labels(chunk, pairing="later")
        final_rows, _ = pair_labels(chunk)
        counts = np.asarray(chunk.traj_count)
        assert len(rows) == int((counts * (counts - 1) // 2).sum())
        assert len(final_rows) == int((counts - 1).sum())
        assert {tuple(r) for r in final_rows} <= {tuple(r) for r in rows}
        owner = _trajectory_of_rows(chunk)
        for r, g, t in rows:
            assert r < g and owner[int(r)] == owner[int(g)] == int(t)
        np.testing.assert_array_equal(
            dx, chunk.tool_position[rows[:, 1]] - chunk.tool_position[rows[:, 0]]
        )


def test_later_pairs_never_cross_the_train_val_split(tiny_box_data):
    train, val, summary = open_pair_datasets(tiny_box_data, val_fraction=0.5, pairing="later")
    assert summary["pairing"] == "later"
    assert len(train) and len(val)
    assert not set(train.trajectories()) & set(val.trajectories())
    store = train.store
    for split in (train, val):
        mine = set(split.trajectories().tolist())
        for chunk_i, r, g, t, _ in split.rows:
            assert int(t) in mine
            owner = _trajectory_of_rows(store.chunks[chunk_i])
            assert owner[int(r)] in mine and owner[int(g)] in mine


def test_an_unknown_pairing_is_refused(tiny_box_data):
    store = TrajectoryStore(tiny_box_data)
    with pytest.raises(ValueError, match="pairing: 'all'; choose one of final, later"):
        pair_labels(store.chunks[0], pairing="all")
