"""`evaluate generalization`: resuming an interrupted run, drawn camera poses, the oracle beside."""

from __future__ import annotations

import numpy as np
import pytest

from deformernet.evaluation.generalization import (
    GeneralizationConfig,
    pose_plan,
    run_generalization,
)
from deformernet.sim.scene import SceneConfig
from deformernet.sim.world import WorldConfig
from tests.evaluation._helpers import tiny_generalization_config


def _toward_goal_centroid(current, goal):
    """A cheap scripted controller: move by the centroid difference (clipped)."""
    d = np.asarray(goal, float).mean(axis=0) - np.asarray(current, float).mean(axis=0)
    return np.clip(d, -0.02, 0.02)


def _cfg(out, **kw) -> GeneralizationConfig:
    return tiny_generalization_config(out, 2, **{"objects_outside": 1, "goals_per_object": 2, **kw})


def _comparable(res: dict) -> list[dict]:
    drop = ("seconds", "timings_s")
    return [{k: v for k, v in e.items() if k not in drop} for e in res["episodes"]]


def test_an_interrupted_evaluation_resumes_with_the_same_results(tmp_path, monkeypatch):
    import deformernet.evaluation.generalization as gen

    whole = run_generalization(_cfg(tmp_path / "whole"), policies={"box": _toward_goal_centroid})
    real = gen._run_episode
    calls = {"n": 0}

    def dies_on_the_third(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(gen, "_run_episode", dies_on_the_third)
    with pytest.raises(KeyboardInterrupt):
        run_generalization(_cfg(tmp_path / "cut"), policies={"box": _toward_goal_centroid})
    assert len(list((tmp_path / "cut" / "episodes").glob("box_*.json"))) == 2
    monkeypatch.setattr(gen, "_run_episode", real)
    ran = []
    monkeypatch.setattr(gen, "_run_episode", lambda *a, **k: ran.append(1) or real(*a, **k))
    resumed = run_generalization(_cfg(tmp_path / "cut"), policies={"box": _toward_goal_centroid})
    assert len(ran) == 2  # only the unfinished episodes ran again
    assert _comparable(resumed) == _comparable(whole)

    def no_time(summary: dict) -> dict:
        return {g: {k: v for k, v in s.items() if k != "mean_seconds"} for g, s in summary.items()}

    assert no_time(resumed["summary"]) == no_time(whole["summary"])


def test_a_run_that_failed_before_any_episode_can_be_rerun_with_other_options(tmp_path):
    with pytest.raises(FileNotFoundError):
        run_generalization(_cfg(tmp_path / "ev", checkpoint=(tmp_path / "typo",)))
    res = run_generalization(
        _cfg(tmp_path / "ev", goals_per_object=1), policies={"box": _toward_goal_centroid}
    )
    assert len(res["episodes"]) == 2


def test_resuming_into_another_evaluations_folder_is_refused(tmp_path):
    run_generalization(
        _cfg(tmp_path / "ev", goals_per_object=1), policies={"box": _toward_goal_centroid}
    )
    with pytest.raises(ValueError, match=r"--out .*another evaluation.*seed"):
        run_generalization(
            _cfg(tmp_path / "ev", goals_per_object=1, seed=5),
            policies={"box": _toward_goal_centroid},
        )


def test_camera_poses_are_drawn_from_fresh_seeds_and_reported_per_pose(tmp_path):
    cfg = _cfg(tmp_path / "poses", camera_poses=2, goals_per_object=1, oracle_beside=True)
    plan = pose_plan(cfg)
    assert [p for p, _, _ in plan] == [0, 1]
    assert len({g for _, g, _ in plan} | {v for _, _, v in plan}) == 4  # all seeds distinct
    res = run_generalization(cfg, policies={"box": _toward_goal_centroid})
    rows = res["episodes"]
    assert [e["camera_pose"] for e in rows] == [0, 0, 1, 1]
    vps = {e["camera_pose"]: e["viewpoint"] for e in rows}
    assert vps[0] != vps[1]
    for e in rows:
        env = cfg.world.envelope
        assert env.elevation_deg[0] <= e["viewpoint"]["elevation_deg"] <= env.elevation_deg[1]
        assert "oracle_final_chamfer_paper" in e and isinstance(e["oracle_success"], bool)
    by_pose = res["summary_by_pose"]
    assert set(by_pose) == {"0", "1"}
    assert (
        by_pose["0"]["inside"]["0.2"]["evaluated"] + by_pose["0"]["inside"]["0.2"]["start_below"]
        == 1
    )
    oracle = res["oracle_beside"]
    assert oracle["inside"]["0.2"]["evaluated"] == sum(
        e["inside"] and e["initial_chamfer_paper"] >= 0.2 for e in rows
    )
    # --mp-method oracle: the chosen grasp IS the oracle's, so both columns agree
    assert all(
        e["final_chamfer_paper"] == pytest.approx(e["oracle_final_chamfer_paper"], abs=1e-9)
        for e in rows
    )
    beyond = run_generalization(
        _cfg(tmp_path / "beyond", camera_poses=1, goals_per_object=1, beyond_envelope=True,
             objects_outside=0),
        policies={"box": _toward_goal_centroid},
    )  # fmt: skip
    vp = beyond["episodes"][0]["viewpoint"]
    env = cfg.world.envelope
    assert not (
        env.elevation_deg[0] <= vp["elevation_deg"] <= env.elevation_deg[1]
        and env.distance[0] <= vp["distance"] <= env.distance[1]
        and (vp["intrinsics"] != "fovy" or env.fovy_deg[0] <= vp["fovy"] <= env.fovy_deg[1])
    )


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"camera_poses": -1}, "--camera-poses: must be"),
        ({"beyond_envelope": True}, "--beyond-envelope: needs --camera-poses"),
        (
            {"camera_poses": 2, "world": WorldConfig(scene=SceneConfig(cameras=2))},
            "--camera-poses: draws one camera per pose",
        ),
    ],
)
def test_bad_pose_options_fail_before_any_work(tmp_path, kw, match):
    with pytest.raises(ValueError, match=match):
        run_generalization(_cfg(tmp_path / "bad", **kw), policies={"box": _toward_goal_centroid})
    assert not (tmp_path / "bad" / "episodes").exists()
