"""Data generation: counts, labels, resume after SIGKILL, worker death, divergence, Ray."""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import tyro

from deformernet.commands.generate import main as main_generate
from deformernet.config import from_dict, load_json, to_dict
from deformernet.data.config import GenerateConfig, displacement_bound
from deformernet.data.format import CorruptChunkError, chunk_path, list_chunks
from deformernet.data.generate import (
    ConfigMismatchError,
    GenerationFailed,
    run_generate,
)
from deformernet.data.trajectories import (
    generate_pair,
    manipulation_candidates,
    material_image,
    pool_organized,
    select_checkpoints,
)
from deformernet.sim.objects import ObjectChoice, ObjectParams, box_mesh
from deformernet.sim.world import SimulationDiverged, SimWorld, WorldConfig
from tests.data._helpers import tiny_generate_config as tiny

REPO = Path(__file__).resolve().parents[2]
# The same tiny, fast settings as CLI flags (for the subprocess tests) as `tiny` sets in a config.
TINY_ARGS = [
    "--target-vertices",
    "150",
    "--displacement-scale",
    "0.3",
    "--world.hold-time",
    "0.2",
    "--world.settle-time",
    "0.5",
    "--no-progress",
]


def env() -> dict[str, str]:
    e = dict(os.environ)
    e.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return e


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("gen")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(work)
        return run_generate(tiny(work / "ds"))


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    """MuJoCo appends its warnings to MUJOCO_LOG.TXT in the working directory: keep it there."""
    monkeypatch.chdir(tmp_path)


def read_all(root: Path) -> dict[int, dict]:
    """Independent h5py read of every chunk (not through the package's reader)."""
    out = {}
    for pair, p in list_chunks(root).items():
        with h5py.File(p, "r") as f:
            out[pair] = {
                "ck": {k: f["checkpoints"][k][()] for k in f["checkpoints"]},
                "tr": {k: f["trajectories"][k][()] for k in f["trajectories"]},
                "grasp": {k: f["grasp"][k][()] for k in f["grasp"]},
                "object": json.loads(f.attrs["object"]),
                "failures": json.loads(f.attrs["failures"]),
                "attempt": int(f.attrs["attempt"]),
            }
    return out


def test_material_image_maps_each_pixel_back_to_its_rest_position() -> None:
    rng = np.random.default_rng(0)
    rest = rng.uniform(-0.05, 0.05, (200, 3))
    now = rest + np.array([0.02, -0.01, 0.03])  # the whole surface moved rigidly
    org = np.zeros((8, 8, 3))
    org[2:5, 3:6] = now[:9].reshape(3, 3, 3)  # pixels that see vertices 0..8
    org[6, 6] = 0.5 * (now[20] + now[20])  # one more, exactly on vertex 20
    mat = material_image(org, now, rest)
    np.testing.assert_allclose(mat[2:5, 3:6].reshape(9, 3), rest[:9], atol=1e-4)
    np.testing.assert_allclose(mat[6, 6], rest[20], atol=1e-4)
    assert (mat[np.all(org == 0, axis=-1)] == 0).all()  # off the object stays zero
    with pytest.raises(ValueError, match="surface vertices"):
        material_image(org, now, rest[:-1])


# -- a tiny generation ----------------------------------------------------------------------------


def test_tiny_generation_counts_labels_and_clouds(tiny_run: Path) -> None:
    meta = json.loads((tiny_run / "meta.json").read_text())
    assert meta["status"] == "complete"
    assert meta["counts"]["pairs"] == 2 and meta["counts"]["trajectories"] == 4
    assert meta["planned"] == {"pairs": 2, "targets_per_pair": 2, "trajectories": 4}
    assert len(meta["objects"]) == 2 and len(meta["chunks"]) == 2
    assert meta["counts"]["pairs_by_family"] == {"box": 2}
    assert "mix" not in meta and "mix" not in meta["data_config"]  # off: not part of the data
    assert (tiny_run / "resolved_config.json").is_file()
    data = read_all(tiny_run)
    assert sorted(data) == [0, 1]
    n_pairs = 0
    for pair, d in data.items():
        ck, tr = d["ck"], d["tr"]
        assert tr["index"].tolist() == [2 * pair, 2 * pair + 1]
        assert ck["cloud"].shape[1:] == (1024, 3) and ck["cloud"].dtype == np.float32
        assert np.isfinite(ck["cloud"]).all()
        assert ck["organized"].shape[1:] == (64, 64, 3)
        assert (np.abs(ck["organized"]).sum(-1) > 0).sum(axis=(1, 2)).min() > 20
        params = ObjectParams.from_dict(d["object"])
        assert params.shape == "box" and params.target_vertices == 150 and params.inside
        bound = displacement_bound(params, tiny(tiny_run))
        grasp = d["grasp"]["tool_position"]
        # The first checkpoint of the first trajectory is the grasp pose.
        np.testing.assert_allclose(ck["tool_position"][0], grasp, atol=1e-6)
        prev_goal, prev_row = None, -1
        for g in range(2):
            s, c = int(tr["start"][g]), int(tr["count"][g])
            assert 2 <= c <= 15
            rows = slice(s, s + c)
            assert (ck["trajectory"][rows] == tr["index"][g]).all()
            assert ck["is_goal"][rows].tolist() == [False] * (c - 1) + [True]
            # Each target is the initial grasp + an offset drawn inside the bounds.
            off = tr["offset"][g]
            np.testing.assert_allclose(tr["target"][g], grasp + off, atol=1e-12)
            assert abs(off[0]) <= bound[0] and 0 <= off[1] <= bound[1] and 0 <= off[2] <= bound[2]
            goal_tool = ck["tool_position"][s + c - 1]
            if tr["reached"][g]:
                assert np.all(np.abs(tr["target"][g] - goal_tool) <= 0.0031)
            np.testing.assert_allclose(tr["final_error"][g], tr["target"][g] - goal_tool)
            # Chained: trajectory g starts where trajectory g-1 ended.
            if prev_goal is not None:
                np.testing.assert_allclose(ck["tool_position"][s], prev_goal, atol=1e-9)
                np.testing.assert_array_equal(ck["cloud"][s], ck["cloud"][prev_row])
            prev_goal, prev_row = goal_tool, s + c - 1
            n_pairs += c - 1
            # Checkpoints are 0.25 s of motion apart.
            t = ck["time"][s : s + c - 1]
            if len(t) > 1:
                np.testing.assert_allclose(np.diff(t), 0.25, atol=0.0051)
            # The tool moved: labels are not trivially zero.
            assert np.linalg.norm(goal_tool - ck["tool_position"][s]) > 1e-3
    assert meta["counts"]["training_pairs"] == n_pairs

    from deformernet.data.dataset import open_pair_datasets

    train, val, summary = open_pair_datasets(tiny_run, val_fraction=0.0)
    assert len(val) == 0 and len(train) == n_pairs == summary["pairs"]["train"]
    for i in range(len(train)):
        item = train[i]
        ci, row, goal, traj, pair = train.rows[i]
        tool = data[int(pair)]["ck"]["tool_position"]
        np.testing.assert_allclose(item["dx"].numpy(), tool[goal] - tool[row], atol=1e-7)
        np.testing.assert_array_equal(item["goal"].numpy(), data[int(pair)]["ck"]["cloud"][goal])


def test_pairs_are_reproducible_by_index(tiny_run: Path) -> None:
    again = generate_pair(tiny(tiny_run), 1)
    with h5py.File(chunk_path(tiny_run, 1), "r") as f:
        np.testing.assert_array_equal(again["checkpoints"]["cloud"], f["checkpoints/cloud"][()])
        np.testing.assert_array_equal(
            again["checkpoints"]["tool_position"], f["checkpoints/tool_position"][()]
        )
        assert again["object"] == json.loads(f.attrs["object"])
    other = generate_pair(tiny(tiny_run, seed=7, targets=1), 1)
    assert other["object"]["dims"] != again["object"]["dims"]


def test_rerun_of_a_finished_folder_changes_nothing(tiny_run: Path) -> None:
    before = {p: p.stat().st_mtime_ns for p in list_chunks(tiny_run).values()}
    run_generate(tiny(tiny_run, workers=2))  # workers is a runtime option: same data
    meta = json.loads((tiny_run / "meta.json").read_text())
    assert meta["runs"][-1]["generated_pairs"] == 0 and meta["status"] == "complete"
    assert {p: p.stat().st_mtime_ns for p in list_chunks(tiny_run).values()} == before


def test_refuses_to_resume_with_a_different_config(tiny_run: Path) -> None:
    with pytest.raises(ConfigMismatchError, match=r"seed: 0 -> 3"):
        run_generate(tiny(tiny_run, seed=3))
    with pytest.raises(ConfigMismatchError, match=r"world.hold_time"):
        cfg = tiny(tiny_run)
        cfg.world.hold_time = 0.3
        run_generate(cfg)
    with pytest.raises(SystemExit, match="different config"):
        main_generate(["--out", str(tiny_run), "--pairs", "3", "--targets", "2", *TINY_ARGS])


def test_a_second_concurrent_run_is_refused(tiny_run: Path) -> None:
    import fcntl

    with open(tiny_run / ".generate.lock", "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running generate holds it
        with pytest.raises(GenerationFailed, match="another `deformernet generate`"):
            run_generate(tiny(tiny_run))


def test_corrupt_chunk_stops_resume_with_its_name(tiny_run: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(tiny_run, ds)
    meta = json.loads((ds / "meta.json").read_text())
    meta.pop("chunks")  # as after a kill: only the file itself can tell
    (ds / "meta.json").write_text(json.dumps(meta))
    bad = chunk_path(ds, 1)
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    with pytest.raises(CorruptChunkError, match=r"pair_00001\.h5"):
        run_generate(tiny(ds))


def test_non_dataset_folder_and_bad_options_are_refused(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ValueError, match="not a dataset folder"):
        run_generate(tiny(tmp_path))
    for kw, msg in [
        ({"object": ObjectChoice(shape="sphere")}, "unknown object type"),
        ({"object": ObjectChoice(stiffness=3)}, "stiffness"),
        ({"pairs": 0}, "pairs"),
        ({"targets": -1}, "targets"),
        ({"organized_size": 50}, "organized_size"),
        ({"organized_size": 0, "material": True}, "material: needs organized"),
        ({"record_every": 0.0}, "record_every"),
        ({"workers": 0}, "workers"),
        ({"object": ObjectChoice(target_vertices=10)}, "target_vertices"),
    ]:
        with pytest.raises(ValueError, match=msg):
            tiny(tmp_path / "new", **kw).resolved()
    with pytest.raises(SystemExit, match="unknown object type"):
        main_generate(["--out", str(tmp_path / "x"), "--shape", "sphere"])
    assert not (tmp_path / "x").exists()


def test_cli_scales() -> None:
    cfg = tyro.cli(GenerateConfig, args=["--out", "d", "--scale", "paper"]).resolved()
    assert (cfg.pairs, cfg.targets, cfg.n_trajectories) == (300, 10, 3000)
    cfg = tyro.cli(GenerateConfig, args=["--out", "d", "--shape", "cylinder", "--stiffness", "10"])
    cfg = cfg.resolved()
    assert (cfg.object.shape, cfg.object.stiffness, cfg.pairs * cfg.targets) == ("cylinder", 10, 30)


def test_run_folder_config_round_trips(tiny_run: Path) -> None:
    saved = load_json(tiny_run / "resolved_config.json")
    assert saved["type"] == "GenerateConfig"
    cfg = from_dict(GenerateConfig, saved["config"])
    assert isinstance(cfg.world, WorldConfig) and cfg.world.hold_time == 0.2
    assert to_dict(cfg) == saved["config"] and cfg.n_trajectories == 4


# -- failures are recorded and replaced -----------------------------------------------------------


def test_divergence_is_recorded_and_replaced(tmp_path: Path, monkeypatch) -> None:
    real_move, real_reset = SimWorld.move_tool_to, SimWorld.reset
    calls = {"move": 0, "reset": 0}

    def move(self, *a, **k):
        calls["move"] += 1
        if calls["move"] == 2:  # the second trajectory's first try
            for _ in range(3):
                self.step(self.tool_position())  # leave the world in a changed state
            raise SimulationDiverged("injected: exploding velocity")
        return real_move(self, *a, **k)

    def reset(self, *a, **k):
        calls["reset"] += 1
        if calls["reset"] == 2:  # the second pair's first object
            raise SimulationDiverged("injected: NaN while settling")
        return real_reset(self, *a, **k)

    monkeypatch.setattr(SimWorld, "move_tool_to", move)
    monkeypatch.setattr(SimWorld, "reset", reset)
    root = run_generate(tiny(tmp_path / "ds"))
    meta = json.loads((root / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["counts"]["trajectories"] == 4
    assert meta["counts"]["failures"] == 2
    assert meta["counts"]["failures_by_stage"] == {"move": 1, "reset": 1}
    reasons = sorted(f["reason"] for f in meta["failures"])
    assert reasons == [
        "SimulationDiverged: injected: NaN while settling",
        "injected: exploding velocity",
    ]
    data = read_all(root)
    assert data[0]["tr"]["attempt"].tolist() == [0, 1]  # redrawn with the next sub-seed
    assert data[1]["attempt"] == 1 and data[1]["failures"][0]["stage"] == "reset"
    # The replacement trajectory starts from the state before the failed try.
    ck, tr = data[0]["ck"], data[0]["tr"]
    first_goal = int(tr["start"][0] + tr["count"][0] - 1)
    np.testing.assert_allclose(ck["tool_position"][tr["start"][1]], ck["tool_position"][first_goal])


def test_pair_that_always_fails_is_reported_not_dropped(tmp_path: Path, monkeypatch) -> None:
    def reset(self, *a, **k):
        raise SimulationDiverged("injected: always")

    monkeypatch.setattr(SimWorld, "reset", reset)
    with pytest.raises(GenerationFailed, match="pair 0: all 2 attempts failed"):
        run_generate(tiny(tmp_path / "ds", pairs=1, targets=1, max_pair_attempts=2))
    meta = json.loads((tmp_path / "ds" / "meta.json").read_text())
    assert meta["status"] == "incomplete"
    assert meta["counts"]["failed_pairs"] == [0] and meta["counts"]["failures"] == 2


# -- resume and parallel ------------------------------------------------------------


def _children(pid: int) -> list[int]:
    """Child process ids of `pid`, from /proc."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_sigkill_mid_run_then_resume(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    cmd = [
        sys.executable, "-m", "deformernet.cli", "generate", "--out", str(out),
        "--pairs", "4", "--targets", "2", *TINY_ARGS,
    ]  # fmt: skip
    # The killed run uses two worker processes; the resume runs in-process (a runtime option).
    proc = subprocess.Popen(
        [*cmd, "--workers", "2"], cwd=tmp_path, env=env(),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    first = chunk_path(out, 0)
    deadline = time.monotonic() + 120
    while not list_chunks(out) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, "the run finished before it could be killed"
    kids = _children(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # Orphaned workers notice the dead driver and exit instead of lingering.
    deadline = time.monotonic() + 15
    while any(_alive(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert kids and not any(_alive(k) for k in kids)
    assert first.exists() or list_chunks(out)
    assert json.loads((out / "meta.json").read_text())["status"] == "incomplete"
    kept = {p: p.stat().st_ino for p in list_chunks(out).values()}
    assert 1 <= len(kept) < 4
    # As if a later kill had hit mid-write: a stray temp file must be ignored and removed.
    stray = out / "chunks" / ".pair_00003.h5.12345.tmp"
    stray.write_bytes(b"\x89HDF partial")
    done = subprocess.run(cmd, cwd=tmp_path, env=env(), capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    assert not stray.exists()
    assert {p: p.stat().st_ino for p in list_chunks(out).values() if p in kept} == kept

    from deformernet.data.dataset import TrajectoryStore, open_pair_datasets

    store = TrajectoryStore(out)
    assert store.complete
    assert store.trajectory_indices().tolist() == list(range(8))
    indices = np.concatenate([c.traj_index for c in store.chunks])
    assert sorted(indices.tolist()) == list(range(8))  # each exactly once
    train, val, _ = open_pair_datasets(out, val_fraction=0.34)
    for ds in (train, val):
        for i in range(len(ds)):
            assert np.isfinite(ds[i]["cloud"].numpy()).all()


def test_dead_worker_has_its_work_redone(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    killed: list[int] = []

    def killer() -> None:
        # Kill a worker early in its life (starting up or simulating its first pair), never
        # while it sends a result: a worker killed half-way through writing its result to the
        # pool's pipe leaves Python's pool waiting for the rest (docs/data.md).
        deadline = time.monotonic() + 120
        kids: list = []
        while time.monotonic() < deadline and not kids:
            kids = [p for p in multiprocessing.active_children() if p.pid]
            time.sleep(0.02)
        time.sleep(0.5)
        if kids and not list_chunks(out):
            os.kill(kids[0].pid, signal.SIGKILL)
            killed.append(kids[0].pid)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    run_generate(tiny(out, pairs=4, targets=1, workers=2))
    t.join(timeout=5)
    assert killed, "no worker process was found to kill before the first result"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["runs"][-1]["restarts"] >= 1
    assert meta["status"] == "complete" and meta["counts"]["trajectories"] == 4
    from deformernet.data.dataset import TrajectoryStore

    assert TrajectoryStore(out).trajectory_indices().tolist() == [0, 1, 2, 3]


def test_ray_local_instance(tmp_path: Path, tiny_run: Path) -> None:
    pytest.importorskip("ray")
    root = run_generate(tiny(tmp_path / "ds", ray="local", workers=2))
    meta = json.loads((root / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["counts"]["trajectories"] == 4
    # Same seeds, same data as the local run.
    a, b = read_all(root), read_all(tiny_run)
    for pair in (0, 1):
        np.testing.assert_array_equal(a[pair]["ck"]["cloud"], b[pair]["ck"]["cloud"])


def test_ray_missing_is_a_clear_error(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(GenerationFailed, match=r"deformernet\[cluster\]"):
        run_generate(tiny(tmp_path / "ds", pairs=1, targets=1, ray="auto"))


# -- building blocks ------------------------------------------------------------


def test_outward_normals_of_a_box() -> None:
    mesh = box_mesh(0.1, 0.16, 0.03, 200)
    n = mesh.vertex_normals()
    v = mesh.vertices
    top_mid = (v[:, 2] > 0.03 - 1e-9) & (np.abs(v[:, 0]) < 0.04) & (np.abs(v[:, 1]) < 0.07)
    np.testing.assert_allclose(n[top_mid], [[0, 0, 1]] * top_mid.sum(), atol=1e-9)
    bottom_mid = (v[:, 2] < 1e-9) & (np.abs(v[:, 0]) < 0.04) & (np.abs(v[:, 1]) < 0.07)
    np.testing.assert_allclose(n[bottom_mid], [[0, 0, -1]] * bottom_mid.sum(), atol=1e-9)


def test_manipulation_candidates_are_free_upward_surface_points() -> None:
    cfg = tiny(Path("unused"))
    for params in (
        ObjectParams(shape="box", target_vertices=150),
        ObjectParams(shape="cylinder", dims={"radius": 0.025, "length": 0.15}, target_vertices=150),
    ):
        w = SimWorld(cfg.world)
        w.reset(params)
        cand = manipulation_candidates(w, cfg)
        v = w.vertex_positions()
        assert len(cand) >= 3
        y0, y1 = v[:, 1].min(), v[:, 1].max()
        assert (v[cand, 1] > y0 + 0.25 * (y1 - y0)).all()
        assert not np.isin(cand, w.scene.mesh.fixed).any()
        assert (v[cand, 2] > 0.5 * v[:, 2].max()).all()  # the upper half: upward-facing
        if params.shape == "box":
            assert (v[cand, 2] > v[:, 2].max() - 0.01).all()
        w.close()


def test_pool_organized_and_checkpoint_selection() -> None:
    img = np.zeros((8, 8, 3), np.float32)
    img[0:4, 0:4] = [1.0, 2.0, 3.0]  # full block
    img[4, 4] = [5.0, 5.0, 5.0]  # 1 of 16 pixels: off the object after pooling
    img[0:4, 4:8][:2] = [2.0, 0.0, 4.0]  # half of the block
    img[0:4, 4:8][:1, :1] = [4.0, 0.0, 8.0]
    out = pool_organized(img, 2)
    np.testing.assert_allclose(out[0, 0], [1, 2, 3])
    np.testing.assert_allclose(out[1, 1], [0, 0, 0])
    np.testing.assert_allclose(out[0, 1], [(7 * 2 + 4) / 8, 0, (7 * 4 + 8) / 8])
    np.testing.assert_array_equal(select_checkpoints(5, 14), np.arange(5))
    idx = select_checkpoints(30, 14)
    assert len(idx) == 14 and idx[0] == 0 and idx[-1] == 29 and (np.diff(idx) > 0).all()


OLD_CAMERA_FIELDS = {"position", "target", "fovy", "width", "height", "table_margin", "noise"}


def _age_dataset(root: Path) -> None:
    """Rewrite a fresh dataset the way the code before ObjectSpec wrote it: no `obj` options or
    new camera fields in the stored config, ObjectParams-style object records."""
    from deformernet.config import save_json
    from deformernet.data.format import file_sha256

    meta = load_json(root / "meta.json")
    for key in ("config", "data_config"):
        assert all(v is None for v in meta[key].pop("obj").values())
        assert meta[key].pop("mix", {"families": None})["families"] is None
        cam = meta[key]["world"]["scene"]["camera"]
        for k in set(cam) - OLD_CAMERA_FIELDS:
            assert cam.pop(k) is None, k

    def legacy(o: dict) -> dict:
        assert o["fixed"] is None and o["mesh"] is None and o["name"] is None
        return {
            "shape": o["family"],
            "dims": o["dims"],
            "young": o["young"],
            "poisson": o["poisson"],
            "density": o["density"],
            "target_vertices": o["target_vertices"],
            "stiffness_class_kpa": o["stiffness_kpa"],
            "inside": o["inside"],
        }

    for p in list_chunks(root).values():
        with h5py.File(p, "r+") as f:
            f.attrs["object"] = json.dumps(legacy(json.loads(f.attrs["object"])))
    meta["objects"] = [{"pair": o["pair"], **legacy(o)} for o in meta["objects"]]
    for c in meta["chunks"]:
        c["size"] = (root / c["file"]).stat().st_size
        c["sha256"] = file_sha256(root / c["file"])
    save_json(root / "meta.json", meta)


def test_old_primitive_datasets_still_open_and_resume(tmp_path: Path) -> None:
    from deformernet.data.dataset import TrajectoryStore
    from deformernet.sim.objects import ObjectSpec

    root = run_generate(tiny(tmp_path / "old", pairs=2, targets=1))
    _age_dataset(root)
    store = TrajectoryStore(root)
    assert store.meta["objects"][0]["shape"] == "box"
    spec = ObjectSpec.from_dict({k: v for k, v in store.meta["objects"][0].items() if k != "pair"})
    assert spec.family == "box" and spec.stiffness_kpa == 5
    before = read_all(root)
    chunk_path(root, 1).unlink()  # an unfinished old run: resume it with today's code
    run_generate(tiny(root, pairs=2, targets=1))
    after = read_all(root)
    assert json.loads((root / "meta.json").read_text())["status"] == "complete"
    for k, v in before[1]["ck"].items():
        np.testing.assert_array_equal(after[1]["ck"][k], v)  # byte-identical data
    assert ObjectSpec.from_dict(after[1]["object"]) == ObjectSpec.from_dict(before[1]["object"])
    TrajectoryStore(root).pair_table()


def test_drawn_camera_poses_are_recorded_per_pair_and_summarized(tmp_path):
    """With --world.viewpoints envelope every pair records the camera it was drawn with; the
    chunk index reads it back, and meta.json summarizes the poses and the refused draws."""
    from deformernet.data.format import read_chunk_index
    from deformernet.sim.viewpoints import CameraEnvelope

    world = WorldConfig(
        hold_time=0.2,
        settle_time=0.5,
        viewpoints="envelope",
        envelope=CameraEnvelope(min_object_pixels=2500),
    )
    with pytest.raises(ValueError, match="--organized-size: drawn cameras"):
        tiny(tmp_path / "bad", world=world).validate()
    root = run_generate(tiny(tmp_path / "ds", world=world, organized_size=0, pairs=3))
    chunks = [read_chunk_index(p) for p in list_chunks(root).values()]
    vps = [c.viewpoint for c in chunks]
    assert all(v is not None for v in vps) and len({json.dumps(v) for v in vps}) == 3
    # the recorded camera is the one the world draws again from the pair's seed
    from deformernet.sim.objects import ObjectSpec
    from deformernet.sim.world import SimWorld

    c = chunks[0]
    with h5py.File(c.path) as f:
        seed = int(f.attrs["world_seed"])
    again = SimWorld(world)
    try:
        again.reset(ObjectSpec.from_dict(c.object), seed)
        assert again.viewpoint.to_dict() == c.viewpoint
        assert again.viewpoint_redraws == c.viewpoint_redraws
    finally:
        again.close()
    meta = json.loads((root / "meta.json").read_text())
    summary = meta["viewpoints"]
    assert summary["mode"] == "envelope" and summary["pairs_with_drawn_camera"] == 3
    assert summary["redraws"] == sum(len(c.viewpoint_redraws) for c in chunks)
    lo, hi = world.envelope.elevation_deg
    assert lo <= summary["elevation_deg"]["min"] <= summary["elevation_deg"]["max"] <= hi
    assert [o["viewpoint"] for o in meta["objects"]] == vps
