"""Training: synthetic data, geometry cache, optimisation, run folder, resume, CLI and torchrun."""

from __future__ import annotations

import itertools
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from deformernet.commands.train import main as main_train
from deformernet.models.config import DeformerNetConfig, EncoderConfig
from deformernet.models.deformernet import DeformerNet
from deformernet.models.policy import load_policy
from deformernet.training.config import Compute, LoopOptions, Schedule, TrainConfig
from deformernet.training.precompute import GeometryCache, collate_pairs
from deformernet.training.synthetic import SyntheticPairDataset
from deformernet.training.train import run_training, train_step

TINY = DeformerNetConfig(
    encoder=EncoderConfig(
        num_points=128, npoints=(32, 8), nsamples=(8, 8), mlps=((16,), (32,), (64,))
    ),
    head=(32, 16, 8),
)
CPU = torch.device("cpu")


def _cfg(
    out: Path, epochs: int = 2, lr: float = 1e-3, loop: dict | None = None, **kw: object
) -> TrainConfig:
    """A tiny run: `epochs` of batches of 8 at `lr`, no progress bars nor TensorBoard; `loop`
    sets `LoopOptions` fields (over `train`'s defaults), `kw` the config's own fields."""
    base: dict[str, object] = {"data": "synthetic:24", "out": out, "model": TINY, **kw}
    return TrainConfig(
        **base,  # type: ignore[arg-type]
        schedule=Schedule(epochs=epochs, batch_size=8, lr=lr),
        compute=Compute(progress=False),
        loop=LoopOptions(precompute_geometry=True, tune_malloc=True, **(loop or {})),
    )


def _batch(n: int, arch: DeformerNetConfig = TINY, seed: int = 0) -> dict[str, object]:
    enc = arch.encoder
    ds = GeometryCache(SyntheticPairDataset(n, seed=seed, num_points=enc.num_points), enc)
    return collate_pairs([ds[i] for i in range(n)])


def test_synthetic_pairs_are_deterministic_and_well_formed() -> None:
    a, b = SyntheticPairDataset(5, seed=3), SyntheticPairDataset(5, seed=3)
    item = a[4]
    assert set(item) == {"cloud", "goal", "dx"}
    assert item["cloud"].shape == (1024, 3) and item["goal"].shape == (1024, 3)
    assert item["dx"].shape == (3,)
    assert all(v.dtype == torch.float32 for v in item.values())
    for k in item:
        assert torch.equal(item[k], b[4][k])
    assert not torch.equal(a[0]["dx"], a[1]["dx"])
    # The goal is the cloud moved along dx (free end fully, fixed end not): the centroid
    # shift points along dx.
    shift = (item["goal"].mean(0) - item["cloud"].mean(0)).double()
    cos = torch.dot(shift, item["dx"].double()) / (shift.norm() * item["dx"].double().norm())
    assert cos > 0.999
    with pytest.raises(IndexError):
        a[5]


def test_geometry_cache_computes_each_cloud_once_and_collates() -> None:
    base = SyntheticPairDataset(3, seed=1, num_points=128)
    shared_goal = base[0]["goal"]
    items = [{**base[i], "goal": shared_goal} for i in range(3)]
    cache = GeometryCache(items, TINY.encoder)  # a list is a fine map-style dataset
    cache.prefill()
    assert cache.computed == 4  # three clouds + one shared goal
    again = cache[1]
    assert cache.computed == 4
    assert again["cloud_geometry"].neighbors[0].dtype == torch.int16
    batch = collate_pairs([cache[i] for i in range(3)])
    assert batch["cloud"].shape == (3, 128, 3) and batch["dx"].shape == (3, 3)
    g = batch["goal_geometry"]
    assert g.centers[0].shape == (3, 32) and g.centers[0].dtype == torch.long
    assert g.neighbors[1].shape == (3, 8, 8)
    assert [d.shape for d in g.densities] == [(3, 128), (3, 32), (3, 8)]
    fresh = GeometryCache(items, TINY.encoder)[1]
    for a, b in zip(fresh["cloud_geometry"], again["cloud_geometry"], strict=True):
        for ta, tb in zip(a, b, strict=True):
            assert torch.equal(ta, tb)


def test_micro_batches_give_the_same_update() -> None:
    batch = _batch(8)
    cfg = _cfg(Path("unused"))
    losses, grads = [], []
    for micro in (8, 3):
        torch.manual_seed(0)
        model = DeformerNet(TINY)
        opt = torch.optim.SGD(model.parameters(), lr=0.0)  # keep the gradients, move nothing
        losses.append(train_step(model, batch, opt, cfg, micro, CPU))
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters()]))
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
    # Equal up to float32 summation order (amplified a little by the GroupNorms).
    assert (grads[0] - grads[1]).norm() <= 1e-4 * grads[0].norm()


def _overfit(arch: DeformerNetConfig, max_steps: int) -> tuple[float, float]:
    torch.manual_seed(0)
    model = DeformerNet(arch)
    batch = _batch(16, arch)
    cfg = _cfg(Path("unused"), model=arch)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = last = train_step(model, batch, opt, cfg, 16, CPU)
    for _ in range(max_steps):
        last = train_step(model, batch, opt, cfg, 16, CPU)
        if last < 0.01 * first:
            break
    return first, last


def test_overfitting_16_samples_small_architecture() -> None:
    first, last = _overfit(TINY, 450)
    assert last < 0.01 * first, (first, last)


@pytest.mark.slow
def test_overfitting_16_samples_full_architecture() -> None:
    first, last = _overfit(DeformerNetConfig(), 450)
    assert last < 0.01 * first, (first, last)


def test_run_folder_contents(tmp_path: Path) -> None:
    out = run_training(_cfg(tmp_path / "run", loop={"tensorboard": True}))
    for sub in ("best", "last"):
        assert (out / sub / "model.safetensors").is_file()
        assert (out / sub / "config.json").is_file()
    assert (out / "last" / "optimizer.safetensors").is_file()
    state = json.loads((out / "last" / "training_state.json").read_text())
    assert state["epoch"] == 1 and state["scheduler"]["last_epoch"] == 2
    config = json.loads((out / "best" / "config.json").read_text())
    assert config["format"] == "deformernet-checkpoint"
    assert config["labels"] == {
        "quantity": "tool displacement",
        "units": "mm",
        "scale_from_metres": 1000.0,
    }
    assert config["data"]["source"] == "synthetic" and config["data"]["train_pairs"] == 22
    assert set(config["metrics"]) >= {"val_mse_mm2", "val_rmse_mm", "train_mse_mm2"}
    assert config["architecture"]["encoder"]["num_points"] == 128
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("epoch,lr,train_mse_mm2,val_mse_mm2") and len(rows) == 3
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    resolved = json.loads((out / "resolved_config.json").read_text())
    assert resolved["type"] == "TrainConfig" and resolved["config"]["schedule"]["epochs"] == 2
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["ranks_identical"] and summary["world_size"] == 1
    policy = load_policy(out / "best")
    cloud = SyntheticPairDataset(1, num_points=300)[0]
    assert np.isfinite(policy(cloud["cloud"].numpy(), cloud["goal"].numpy())).all()
    no_pickle = load_file(str(out / "last" / "optimizer.safetensors"))
    assert any(k.endswith("exp_avg_sq") for k in no_pickle)


def test_resume_continues_from_the_last_epoch(tmp_path: Path) -> None:
    straight = run_training(_cfg(tmp_path / "straight", epochs=3))
    interrupted = run_training(_cfg(tmp_path / "resumed", epochs=1))
    resumed = run_training(_cfg(tmp_path / "resumed", epochs=3, loop={"resume": True}))
    assert resumed == interrupted
    a = DeformerNet.from_pretrained(straight / "last")
    b = DeformerNet.from_pretrained(resumed / "last")
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb), ka
    rows = (resumed / "metrics.csv").read_text().strip().splitlines()[1:]
    assert [r.split(",")[0] for r in rows] == ["1", "2", "3"]
    straight_rows = (straight / "metrics.csv").read_text().strip().splitlines()[1:]
    for r1, r2 in zip(rows, straight_rows, strict=True):  # all but the timing columns
        assert r1.split(",")[:8] == r2.split(",")[:8]
    summary = json.loads((resumed / "train_summary.json").read_text())
    assert summary["resumed_from_epoch"] == 1
    # Resuming a finished run trains nothing and changes nothing.
    run_training(_cfg(tmp_path / "resumed", epochs=3, loop={"resume": True}))
    c = DeformerNet.from_pretrained(resumed / "last")
    assert all(
        torch.equal(x, y)
        for x, y in zip(b.state_dict().values(), c.state_dict().values(), strict=True)
    )


def test_resume_guards(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no last/ checkpoint"):
        run_training(_cfg(tmp_path / "empty", loop={"resume": True}))
    run_training(_cfg(tmp_path / "run", epochs=1))
    with pytest.raises(FileExistsError, match="--resume"):
        run_training(_cfg(tmp_path / "run", epochs=1))
    other = DeformerNetConfig(encoder=TINY.encoder, head=(16, 8))
    with pytest.raises(ValueError, match="architecture differs"):
        run_training(_cfg(tmp_path / "run", epochs=2, loop={"resume": True}, model=other))


def test_cli_parses_train_config(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    argv = [
        "--data", "synthetic:12", "--out", str(out), "--epochs", "1", "--batch-size", "4",
        "--no-progress", "--no-tensorboard", "--model.encoder.num-points", "128",
        "--model.encoder.npoints", "32", "8", "--model.encoder.nsamples", "8", "8",
        "--model.head", "16", "8", "--lr", "0.002", "--bf16",
    ]  # fmt: skip
    run = main_train(argv)
    resolved = json.loads((run / "resolved_config.json").read_text())["config"]
    assert resolved["schedule"]["lr"] == 0.002 and resolved["loop"]["bf16"] is True
    assert resolved["model"]["encoder"]["npoints"] == [32, 8]
    config = json.loads((run / "best" / "config.json").read_text())
    assert np.isfinite(config["metrics"]["val_mse_mm2"])
    # The run records its own provenance: the command that ran, when, on what.
    prov = json.loads((run / "resolved_config.json").read_text())["provenance"]
    assert prov["command"] == "deformernet train " + " ".join(argv)
    assert prov["finished_utc"] >= prov["started_utc"] and prov["world_size"] == 1
    assert prov["hardware"]["cpu_cores"] and prov["hardware"]["torch_threads"] >= 1
    assert prov["hardware"]["cuda_devices"] == "none" or prov["hardware"]["cuda_device_count"]
    assert prov["data"] == [{"path": "synthetic:12"}]
    assert config["provenance"]["command"] == prov["command"]


def test_bad_data_argument(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="synthetic:N"):
        run_training(_cfg(tmp_path / "bad", data="synthetic:many"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
@pytest.mark.parametrize("extra", [[], ["--pairs-per-goal", "2"]], ids=["shuffled", "grouped"])
def test_torchrun_two_processes_end_with_identical_weights(tmp_path: Path, extra) -> None:
    out = tmp_path / "ddp"
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [
        str(torchrun), "--nproc_per_node", "2", "--master-port", str(_free_port()),
        "-m", "deformernet.commands.train", "--data", "synthetic:40", "--out", str(out),
        "--epochs", "2", "--batch-size", "8", "--no-progress",
        "--model.encoder.num-points", "128", "--model.encoder.npoints", "32", "8",
        "--model.encoder.nsamples", "8", "8", "--model.head", "32", "16", "8",
        "--model.encoder.mlps.0", "16", "--model.encoder.mlps.1", "32",
        "--model.encoder.mlps.2", "64", *extra,
    ]  # fmt: skip
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["world_size"] == 2
    digests = summary["rank_param_sha256"]
    assert len(digests) == 2 and digests[0] == digests[1]
    if extra:  # the grouped order pads the last blocks, so the losses are not compared
        return
    # The same run in one process: DDP averages the two half-batch gradients, which is the
    # full-batch gradient, so the first epoch's training loss agrees closely.
    single = run_training(_cfg(tmp_path / "single", data="synthetic:40", epochs=2))
    rows_ddp = (out / "metrics.csv").read_text().splitlines()[1:]
    rows_one = (single / "metrics.csv").read_text().splitlines()[1:]
    assert float(rows_ddp[0].split(",")[2]) == pytest.approx(
        float(rows_one[0].split(",")[2]), rel=1e-3
    )


def test_init_fine_tunes_from_a_checkpoint_and_adopts_its_architecture(tmp_path: Path) -> None:
    source = run_training(_cfg(tmp_path / "source", epochs=1))
    # The run asks for the default (large) architecture, but --init's weights decide it.
    tuned = run_training(
        _cfg(tmp_path / "tuned", epochs=1, init=str(source), lr=1e-9, model=DeformerNetConfig())
    )
    a = DeformerNet.from_pretrained(source / "best")
    b = DeformerNet.from_pretrained(tuned / "last")
    config = b.info
    assert config["architecture"]["encoder"]["num_points"] == 128
    diffs = [
        (va - vb).abs().max().item()
        for va, vb in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
        if va.is_floating_point()
    ]
    assert max(diffs) < 1e-5  # a 1e-9 learning rate leaves the loaded weights in place
    moved = run_training(_cfg(tmp_path / "moved", epochs=1, init=str(source), lr=1e-2))
    c = DeformerNet.from_pretrained(moved / "last")
    assert any(
        not torch.equal(va, vc)
        for va, vc in zip(a.state_dict().values(), c.state_dict().values(), strict=True)
    )
    with pytest.raises(FileNotFoundError):
        run_training(_cfg(tmp_path / "missing", init=str(tmp_path / "nope")))
    with pytest.raises(ValueError, match="exclude"):
        _cfg(tmp_path / "both", init=str(source), loop={"resume": True})


def _shared_goal_batch(n_goals: int, per_goal: int) -> dict[str, object]:
    """Pairs whose goals repeat, as one trajectory's checkpoints share its final shape."""
    base = SyntheticPairDataset(n_goals * per_goal, seed=5, num_points=TINY.encoder.num_points)
    items = [
        {**base[i], "goal": base[(i // per_goal) * per_goal]["goal"]} for i in range(len(base))
    ]
    cache = GeometryCache(items, TINY.encoder)
    return collate_pairs([cache[i] for i in range(len(items))])


def test_a_shared_goal_is_encoded_once_with_the_same_update() -> None:
    """`goal_key` (a hash of the goal's coordinates): the displacement task encodes each
    distinct goal of a chunk once; loss and gradients equal those of the full batch."""
    from deformernet.training.precompute import distinct_goals

    batch = _shared_goal_batch(2, 4)
    key = batch["goal_key"]
    assert key.dtype == torch.int64 and len(set(key.tolist())) == 2
    keys = torch.tensor([7, 7, -3, 7, 5, -3])
    first, rows = distinct_goals(keys)
    assert sorted(first.tolist()) == [0, 2, 4]  # the first pair of each goal
    assert torch.equal(keys[first][rows], keys)  # every pair finds its own goal
    cfg = _cfg(Path("unused"))
    results = {}
    for name, b in (
        ("shared", batch),
        ("full", {k: v for k, v in batch.items() if k != "goal_key"}),
    ):
        for micro in (8, 3):
            torch.manual_seed(0)
            model = DeformerNet(TINY)
            sizes: list[int] = []
            real = model.encoder.forward

            def counted(c, g=None, real=real, sizes=sizes):  # type: ignore[no-untyped-def]
                sizes.append(c.shape[0])
                return real(c, g)

            model.encoder.forward = counted
            opt = torch.optim.SGD(model.parameters(), lr=0.0)
            loss = train_step(model, b, opt, cfg, micro, CPU)
            grad = torch.cat([p.grad.flatten() for p in model.parameters()])
            results[name, micro] = (loss, grad, sizes)
    # full batch: current and goal of every pair; shared: the 2 goals once per chunk
    assert results["full", 8][2] == [8, 8]
    assert results["shared", 8][2] == [8, 2]
    assert results["shared", 3][2] == [3, 1, 3, 2, 2, 1]  # chunks 0-2, 3-5, 6-7
    for micro in (8, 3):
        (l0, g0, _), (l1, g1, _) = results["full", micro], results["shared", micro]
        assert l1 == pytest.approx(l0, rel=1e-5)
        assert (g1 - g0).norm() <= 1e-4 * g0.norm()


def test_goal_grouped_batches_keep_every_pair_once() -> None:
    from deformernet.training.precompute import GoalGroupedSampler

    keys = np.array([0] * 7 + [1] * 5 + [2] * 3 + [3])
    s = GoalGroupedSampler(keys, pairs_per_goal=4, batch_size=8, seed=1)
    order = list(s)
    assert sorted(order) == list(range(16)) and len(s) == 16
    assert list(s) == order  # the same epoch, the same order
    s.set_epoch(1)
    assert list(s) != order and sorted(s) == list(range(16))
    # runs of one goal (7 -> 4 + 3, 5 -> 4 + 1, 3, 1: six runs; two of a goal may meet)
    runs = [len(list(g)) for _, g in itertools.groupby(keys[order])]
    assert len(runs) <= 6
    chunks = [set(keys[order[a : a + 4]].tolist()) for a in range(0, 16, 4)]
    assert sum(len(c) for c in chunks) <= 8  # vs ~12 distinct goals per 4 chunks shuffled freely
    # torchrun: each process a share of whole blocks, all pairs covered, equal lengths
    shards = [list(GoalGroupedSampler(keys, 4, 4, seed=1, rank=r, world=3)) for r in range(3)]
    assert len({len(x) for x in shards}) == 1 and set().union(*shards) == set(range(16))
    assert list(GoalGroupedSampler(keys, 1, 8, seed=1)) != order  # 1: a plain shuffle
    with pytest.raises(ValueError, match="pairs_per_goal: must be at least 1"):
        GoalGroupedSampler(keys, 0, 8)
    for bad in (0, 9, True):
        with pytest.raises(ValueError, match="pairs_per_goal: must be a whole number"):
            _cfg(Path("unused"), loop={"pairs_per_goal": bad})


def test_training_with_goal_grouped_batches_runs(tmp_path: Path) -> None:
    out = run_training(_cfg(tmp_path / "run", loop={"pairs_per_goal": 2}, epochs=1))
    assert (out / "best" / "model.safetensors").is_file()
    resolved = json.loads((out / "resolved_config.json").read_text())
    assert resolved["config"]["loop"]["pairs_per_goal"] == 2
