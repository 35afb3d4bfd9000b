"""Mixed training data (`--mix.families`): families, stiffness, held-out family, resume, seeds."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import tyro

import deformernet.data.generate as gen_mod
from deformernet.commands.generate import main as main_generate
from deformernet.data.config import GenerateConfig, MixConfig, config_differences, data_fields
from deformernet.data.format import chunk_path, list_chunks
from deformernet.data.generate import ConfigMismatchError, run_generate
from deformernet.data.trajectories import generate_pair, mixed_family
from deformernet.sim.objects import FAMILIES, ObjectChoice, ObjectOptions, ObjectSpec
from tests.data._helpers import tiny_generate_config

MIX = MixConfig(families=("box", "cylinder", "ellipsoid", "blob"), exclude=("blob",))
ACTIVE = ("box", "cylinder", "ellipsoid")


def tiny(out: Path, **kw) -> GenerateConfig:
    return tiny_generate_config(out, **{"pairs": 4, "seed": 3, "mix": MIX, **kw})


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo's MUJOCO_LOG.TXT


@pytest.fixture(scope="module")
def mixed_run(tmp_path_factory) -> dict:
    """A 4 x 2 mixed run interrupted after two pairs, then resumed with the same command."""
    work = tmp_path_factory.mktemp("mix")
    root = work / "ds"
    calls = []
    real = gen_mod.generate_pair

    def interrupted(cfg, i):
        if len(calls) == 2:
            raise KeyboardInterrupt  # as Ctrl-C between two pairs
        calls.append(i)
        return real(cfg, i)

    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(work)
        mp.setattr(gen_mod, "generate_pair", interrupted)
        with pytest.raises(KeyboardInterrupt):
            run_generate(tiny(root))
        first = {i: p.stat().st_ino for i, p in list_chunks(root).items()}
        status = json.loads((root / "meta.json").read_text())["status"]
        mp.setattr(gen_mod, "generate_pair", real)
        run_generate(tiny(root))
    return {"root": root, "first": first, "status_after_kill": status}


def _objects(root: Path) -> dict[int, dict]:
    out = {}
    for i, p in list_chunks(root).items():
        with h5py.File(p, "r") as f:
            out[i] = json.loads(f.attrs["object"])
    return out


def test_mixed_run_resumes_without_duplicates(mixed_run: dict) -> None:
    from deformernet.data.dataset import TrajectoryStore, open_pair_datasets

    root = mixed_run["root"]
    assert mixed_run["status_after_kill"] == "incomplete"
    assert sorted(mixed_run["first"]) == [0, 1]
    after = {i: p.stat().st_ino for i, p in list_chunks(root).items()}
    assert sorted(after) == [0, 1, 2, 3]
    assert {i: after[i] for i in mixed_run["first"]} == mixed_run["first"]  # kept, not redone
    meta = json.loads((root / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["counts"]["trajectories"] == 8
    assert [r["generated_pairs"] for r in meta["runs"]] == [2]  # the killed run wrote no meta
    store = TrajectoryStore(root)
    idx = np.concatenate([c.traj_index for c in store.chunks])
    assert sorted(idx.tolist()) == list(range(8))  # each trajectory exactly once
    train, _, _ = open_pair_datasets(root, val_fraction=0.0)
    assert len(train) == meta["counts"]["training_pairs"] > 0


def test_each_pair_records_its_family_and_stiffness(mixed_run: dict) -> None:
    root = mixed_run["root"]
    objs = _objects(root)
    cfg = tiny(root).resolved()
    for i, o in objs.items():
        spec = ObjectSpec.from_dict(o)
        assert spec.family == mixed_family(cfg, i) and spec.family in ACTIVE
        assert spec.stiffness_kpa is None and 1000.0 <= spec.young <= 10000.0
        assert spec.inside is True and spec.target_vertices == 150
    assert len({o["young"] for o in objs.values()}) == 4  # continuous, not classes
    meta = json.loads((root / "meta.json").read_text())
    counts = meta["counts"]["pairs_by_family"]
    assert sum(counts.values()) == 4 and set(counts) <= set(ACTIVE)
    assert all(counts.get(f, 0) >= 1 for f in ACTIVE)  # 4 pairs over 3 families: 2 + 1 + 1
    assert "blob" not in counts and meta["mix"]["excluded"] == ["blob"]
    per = meta["mix"]["per_family"]
    assert {f: v["pairs"] for f, v in per.items() if v["pairs"]} == counts
    for f, v in per.items():
        kpa = [o["young"] / 1000 for o in objs.values() if o["family"] == f]
        assert v["young_kpa"] == {"min": min(kpa), "max": max(kpa)}
        assert v["trajectories"] == 2 * len(kpa)
    assert {o["pair"]: o["family"] for o in meta["objects"]} == {
        i: o["family"] for i, o in objs.items()
    }


def test_mixed_pairs_are_reproducible_from_the_seed(mixed_run: dict) -> None:
    root = mixed_run["root"]
    again = generate_pair(tiny(root), 2)
    with h5py.File(chunk_path(root, 2), "r") as f:
        for k in ("cloud", "tool_position", "organized"):
            np.testing.assert_array_equal(again["checkpoints"][k], f[f"checkpoints/{k}"][()])
        assert again["object"] == json.loads(f.attrs["object"])
    other = generate_pair(tiny(root, seed=4, targets=1), 2)
    assert other["object"]["young"] != again["object"]["young"]


def test_resume_with_other_mix_options_is_refused(mixed_run: dict) -> None:
    root = mixed_run["root"]
    with pytest.raises(ConfigMismatchError, match="mix"):
        run_generate(tiny(root, mix=MixConfig()))  # mixing turned off
    with pytest.raises(ConfigMismatchError, match="mix.stiffness_kpa_range"):
        run_generate(tiny(root, mix=MixConfig(**{**vars(MIX), "stiffness_kpa_range": (1, 5)})))


def test_families_are_balanced_and_seeded() -> None:
    cfg = GenerateConfig(out=Path("d"), pairs=12, mix=MixConfig(families=("all",))).resolved()
    fams = [mixed_family(cfg, i) for i in range(12)]
    assert sorted(fams) == sorted(FAMILIES * 2)  # 12 pairs over 6 families: 2 each
    assert all(sorted(fams[b : b + 6]) == sorted(FAMILIES) for b in (0, 6))
    assert fams == [mixed_family(cfg, i) for i in range(12)]
    seeds = [
        [
            mixed_family(GenerateConfig(out=Path("d"), seed=s, mix=cfg.mix).resolved(), i)
            for i in range(6)
        ]
        for s in range(4)
    ]
    assert len({tuple(x) for x in seeds}) > 1  # the order depends on the seed
    held = dataclass_replace_mix(cfg, exclude=("blob",))
    assert "blob" not in {mixed_family(held, i) for i in range(50)}


def dataclass_replace_mix(cfg: GenerateConfig, **kw) -> GenerateConfig:
    import dataclasses

    return dataclasses.replace(cfg, mix=dataclasses.replace(cfg.mix, **kw)).resolved()


def test_stiffness_is_drawn_over_the_whole_range() -> None:
    rng = np.random.default_rng(0)
    log = np.array([MixConfig().sample_young(rng) for _ in range(4000)]) / 1000
    assert log.min() >= 1.0 and log.max() <= 10.0
    assert 2.9 < np.median(log) < 3.45  # log-uniform: median sqrt(1 * 10) = 3.16 kPa
    assert 0.27 < np.mean(log < 2.0) < 0.33  # log10(2) = 0.30 of the pairs below 2 kPa
    uni = MixConfig(stiffness_distribution="uniform")
    u = np.array([uni.sample_young(rng) for _ in range(4000)]) / 1000
    assert 5.2 < np.median(u) < 5.8 and 0.08 < np.mean(u < 2.0) < 0.14


def test_mix_options_validate_with_one_clear_line(tmp_path: Path) -> None:
    for mix, kw, msg in [
        (MixConfig(families=("box", "sphere")), {}, "mix.families: unknown family 'sphere'"),
        (MixConfig(families=("box", "box")), {}, "mix.families: box given more than once"),
        (MixConfig(families=()), {}, "mix.families: give at least one"),
        (MixConfig(families=("all", "box")), {}, "'all' stands alone"),
        (MixConfig(exclude=("blob",)), {}, "mix.exclude: needs --mix.families"),
        (MixConfig(families=("box",), exclude=("blob",)), {}, "blob is not in mix.families"),
        (MixConfig(families=("box",), exclude=("box",)), {}, "excludes every family"),
        (MixConfig(families=("box",), stiffness_kpa_range=(5, 1)), {}, "stiffness_kpa_range"),
        (MixConfig(families=("box",), stiffness_kpa_range=(0, 1)), {}, "stiffness_kpa_range"),
        (MixConfig(families=("box",), inside_fraction=1.5), {}, "mix.inside_fraction"),
        (
            MixConfig(families=("box",)),
            {"object": ObjectChoice(obj=ObjectOptions(object="blob"))},
            "drop --object",
        ),
        (MixConfig(families=("box",)), {"dims": {"radius": 0.1}}, "drop --dims"),
    ]:
        with pytest.raises(ValueError, match=msg):
            GenerateConfig(out=tmp_path, mix=mix, **kw).resolved()
    with pytest.raises(SystemExit, match="mix.families: unknown family"):
        main_generate(["--out", str(tmp_path / "x"), "--mix.families", "box", "cube"])
    assert not (tmp_path / "x").exists()


def test_cli_spelling_and_old_configs_resume() -> None:
    cfg = tyro.cli(
        GenerateConfig,
        args=["--out", "d", "--mix.families", "all", "--mix.exclude", "blob", "--camera-jitter-mm",
              "5", "--mix.stiffness-kpa-range", "1", "10"],
    ).resolved()  # fmt: skip
    assert cfg.mix.active_families() == tuple(f for f in FAMILIES if f != "blob")
    assert cfg.world.scene.camera.jitter_mm == 5.0
    off = data_fields(GenerateConfig(out=Path("d")).resolved())
    assert "mix" not in off  # off: not part of the data, so older datasets resume
    old = {k: v for k, v in off.items() if k not in ("mix", "obj")}
    assert config_differences(old, off) == []
    on = data_fields(cfg)
    assert [d.split(":")[0] for d in config_differences(off, on)] == [
        "mix",
        "world.scene.camera.jitter_mm",
    ]
