"""Pair datasets: item format, labels, leak-free deterministic split, corrupt chunks, show."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from deformernet.commands.data_show import main as main_data_show
from deformernet.data.dataset import (
    TrajectoryStore,
    open_organized_datasets,
    open_pair_datasets,
    split_trajectories,
)
from deformernet.data.format import CorruptChunkError, chunk_path
from deformernet.data.generate import run_generate
from tests.data._helpers import tiny_generate_config


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "box5"
    cfg = tiny_generate_config(out, pairs=3, targets=3, organized_size=32)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cfg.out.parent)
        return run_generate(cfg)


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    """MuJoCo appends its warnings to MUJOCO_LOG.TXT in the working directory: keep it there."""
    monkeypatch.chdir(tmp_path)


def test_items_are_the_trainers_format(ds: Path) -> None:
    train, val, summary = open_pair_datasets(ds, val_fraction=0.3, seed=0)
    assert len(train) > 0 and len(val) > 0
    item = train[0]
    assert set(item) == {"cloud", "goal", "dx"}
    assert item["cloud"].shape == (1024, 3) and item["cloud"].dtype == torch.float32
    assert item["goal"].shape == (1024, 3) and item["goal"].dtype == torch.float32
    assert item["dx"].shape == (3,) and item["dx"].dtype == torch.float32
    batch = next(iter(DataLoader(train, batch_size=4, shuffle=True)))
    assert batch["cloud"].shape == (4, 1024, 3) and batch["dx"].shape == (4, 3)
    json.dumps(summary)  # JSON-ready, the trainer stores it with the checkpoint
    assert summary["pairs"] == {"train": len(train), "val": len(val)}
    assert summary["trajectories"]["train"] + summary["trajectories"]["val"] == 9
    assert summary["label_units"] == "m" and summary["cloud_points"] == 1024
    assert summary["shape"] == "box" and summary["stiffness_kpa"] == 5
    with pytest.raises(IndexError):
        train[len(train)]


def test_labels_and_goals_come_from_the_same_trajectory(ds: Path) -> None:
    train, _, _ = open_pair_datasets(ds, val_fraction=0.0)
    store = TrajectoryStore(ds)
    n = 0
    for t in store.trajectory_indices():
        rec = store.trajectory(int(t))
        sel = np.flatnonzero(train.rows[:, 3] == t)
        assert len(sel) == len(rec.cloud) - 1  # every checkpoint but the goal itself
        for k, i in enumerate(sel):
            item = train[int(i)]
            np.testing.assert_array_equal(item["goal"].numpy(), rec.cloud[-1])
            np.testing.assert_array_equal(item["cloud"].numpy(), rec.cloud[k])
            np.testing.assert_allclose(
                item["dx"].numpy(), rec.tool_position[-1] - rec.tool_position[k], atol=1e-7
            )
        n += len(sel)
    assert n == len(train)
    with_goal, _, _ = open_pair_datasets(ds, val_fraction=0.0, include_goal=True)
    assert len(with_goal) == n + 9
    assert min(float(with_goal[i]["dx"].norm()) for i in range(len(with_goal))) == 0.0


def test_split_has_no_leakage_and_is_deterministic(ds: Path) -> None:
    splits = {}
    for seed in range(6):
        tr, va, s = open_pair_datasets(ds, val_fraction=0.34, seed=seed)
        t_tr, t_va = set(tr.trajectories().tolist()), set(va.trajectories().tolist())
        assert not t_tr & t_va
        assert t_tr | t_va == set(range(9))
        assert sorted(t_va) == s["val_trajectories"] and len(t_va) == 3
        tr2, va2, _ = open_pair_datasets(ds, val_fraction=0.34, seed=seed)
        np.testing.assert_array_equal(tr.rows, tr2.rows)
        np.testing.assert_array_equal(va.rows, va2.rows)
        splits[seed] = tuple(sorted(t_va))
    assert len(set(splits.values())) > 1  # the seed matters
    # By pair: whole objects on one side.
    tr, va, _ = open_pair_datasets(ds, val_fraction=0.34, seed=1, split_by="pair")
    assert not set(tr.rows[:, 4].tolist()) & set(va.rows[:, 4].tolist())
    assert len(set(va.rows[:, 4].tolist())) == 1


def test_split_function_edges() -> None:
    t = np.arange(10)
    tr, va = split_trajectories(t, 0.0, 0)
    assert len(va) == 0 and len(tr) == 10
    tr, va = split_trajectories(t, 0.01, 0)  # rounds to 0 but a val set was asked for
    assert len(va) == 1
    tr, va = split_trajectories(np.arange(2), 0.9, 0)
    assert len(tr) == 1 and len(va) == 1
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="val_fraction"):
            split_trajectories(t, bad, 0)


def test_organized_pairs(ds: Path) -> None:
    train, val, _ = open_organized_datasets(ds, val_fraction=0.34, seed=2)
    plain, plain_val, _ = open_pair_datasets(ds, val_fraction=0.34, seed=2)
    np.testing.assert_array_equal(train.rows, plain.rows)  # the same split
    item = train[0]
    assert item["organized"].shape == (32, 32, 3) and item["goal_organized"].shape == (32, 32, 3)
    on = item["organized"].abs().sum(-1) > 0
    assert on.sum() > 10
    z = item["organized"][on][:, 2]
    assert (z > 0.004).all() and (z < 0.3).all()  # on the object, above the table


def test_missing_folder_and_corrupt_chunks_are_clear(ds: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such dataset folder"):
        open_pair_datasets(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="meta.json"):
        open_pair_datasets(tmp_path / "empty")

    # Truncated: meta.json's recorded size catches it before h5py even opens the file.
    trunc = tmp_path / "trunc"
    shutil.copytree(ds, trunc)
    p = chunk_path(trunc, 2)
    p.write_bytes(p.read_bytes()[:-5000])
    with pytest.raises(CorruptChunkError, match=r"pair_00002\.h5.*bytes, meta.json recorded"):
        open_pair_datasets(trunc)
    # Without the recorded sizes h5py's own error is wrapped, still naming the file.
    meta = json.loads((trunc / "meta.json").read_text())
    meta.pop("chunks")
    (trunc / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CorruptChunkError, match=r"pair_00002\.h5"):
        open_pair_datasets(trunc)

    # A flipped byte inside one compressed cloud row (same size): meta.json's sha256 refuses the
    # chunk when the dataset is opened, not on the first item read.
    flip = tmp_path / "flip"
    shutil.copytree(ds, flip)
    p = chunk_path(flip, 1)
    with h5py.File(p, "r") as f:
        info = f["checkpoints/cloud"].id.get_chunk_info(1)
    raw = bytearray(p.read_bytes())
    raw[info.byte_offset + info.size // 2] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(CorruptChunkError, match=r"pair_00001\.h5.*sha256 .* meta.json recorded"):
        open_pair_datasets(flip, val_fraction=0.0)
    # Without a recorded sha256 the Fletcher-32 check still reports it on read.
    meta = json.loads((flip / "meta.json").read_text())
    for c in meta["chunks"]:
        c.pop("sha256")
    (flip / "meta.json").write_text(json.dumps(meta))
    train, val, _ = open_pair_datasets(flip, val_fraction=0.0)  # structure still fine
    row_of = {(int(r[4]), int(r[1])): i for i, r in enumerate(train.rows)}
    with pytest.raises(CorruptChunkError, match=r"pair_00001\.h5.*checkpoints/cloud"):
        train[row_of[(1, 1)]]


def test_show_writes_a_png(ds: Path, tmp_path: Path) -> None:
    out = main_data_show([str(ds), "--out", str(tmp_path / "show.png"), "--pairs", "3"])
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    with pytest.raises(SystemExit, match="no such dataset folder"):
        main_data_show([str(tmp_path / "missing"), "--out", str(tmp_path / "x.png")])
