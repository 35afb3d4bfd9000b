import json

import numpy as np

from deformernet.control.servo import ServoConfig
from deformernet.evaluation.generalization import GeneralizationConfig, run_generalization


def test_generalization_protocol_with_a_scripted_policy(tmp_path, monkeypatch):
    import deformernet.evaluation.generalization as gen

    goals = []
    real = gen.goal_episodes

    def recording(*args, **kwargs):
        for ep in real(*args, **kwargs):
            goals.append(ep.goal_tool_position)
            yield ep

    monkeypatch.setattr(gen, "goal_episodes", recording)
    robots = []
    real_robot = gen.SimRobot

    def robot_factory(world):
        r = real_robot(world)
        robots.append(r)
        return r

    monkeypatch.setattr(gen, "SimRobot", robot_factory)

    def oracle(current, goal):
        return np.clip(goals[-1] - robots[-1].tool_position(), -0.04, 0.04)

    cfg = GeneralizationConfig(
        out=tmp_path / "ev",
        objects_inside=1,
        objects_outside=1,
        goals_per_object=1,
        target_vertices=150,
        servo=ServoConfig(max_steps=6),
        mp_method="oracle",
        progress=False,
    )
    res = run_generalization(cfg, policies={"box": oracle})
    data = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert len(data["episodes"]) == 2 == len(res["episodes"])
    for e in data["episodes"]:
        for k in (
            "object_type",
            "inside",
            "initial_chamfer_paper",
            "final_chamfer_paper",
            "initial_chamfer_mm",
            "final_chamfer_mm",
            "steps",
            "seconds",
            "stop_reason",
        ):
            assert k in e
        assert e["final_chamfer_mm"] < e["initial_chamfer_mm"]
    assert {e["inside"] for e in data["episodes"]} == {True, False}
    for f in ("results.csv", "final_chamfer_boxplot.png", "success_vs_tolerance.png"):
        assert (tmp_path / "ev" / f).stat().st_size > 0
    assert "oracle" in data["manipulation_point"]


def test_missing_model_is_a_clear_error(tmp_path):
    import pytest

    cfg = GeneralizationConfig(out=tmp_path, shape=("box",), checkpoint=(tmp_path / "nope",))
    with pytest.raises(FileNotFoundError, match="nope: no such checkpoint"):
        run_generalization(cfg)


def test_several_object_types_each_get_their_own_model(tmp_path):
    import pytest

    from deformernet.evaluation.generalization import _checkpoints
    from deformernet.models.zoo import shipped_checkpoint

    calls = []

    def policy_for(name):
        def policy(current, goal):
            calls.append(name)
            return np.zeros(3)

        return policy

    cfg = GeneralizationConfig(
        out=tmp_path / "ev", shape=("box", "cylinder"), stiffness=(1, 10), objects_inside=1,
        objects_outside=0, goals_per_object=1, target_vertices=150,
        servo=ServoConfig(max_steps=1), mp_method="oracle", progress=False,
    )  # fmt: skip
    names = ["box_1kpa", "box_10kpa", "cylinder_1kpa", "cylinder_10kpa"]
    res = run_generalization(cfg, policies={n: policy_for(n) for n in names})
    assert [e["object_type"] for e in res["episodes"]] == names
    assert [e["stiffness_kpa"] for e in res["episodes"]] == [1, 10, 1, 10]
    assert set(calls) == set(names)
    assert set(res["summary"]) == {f"{n}/inside" for n in names}
    # --models-dir: a run folder per type (its best/ is used), shipped models for the rest.
    run = tmp_path / "models" / "box_1kpa" / "best"
    run.mkdir(parents=True)
    paths = _checkpoints(
        GeneralizationConfig(shape=("box",), stiffness=(1, 5), models_dir=tmp_path / "models"),
        [("box", 1), ("box", 5)],
    )
    assert paths == {"box_1kpa": run, "box_5kpa": shipped_checkpoint("box", 5)}
    with pytest.raises(ValueError, match="one per object type"):
        _checkpoints(
            GeneralizationConfig(stiffness=(1, 5), checkpoint=(run,)), [("box", 1), ("box", 5)]
        )
    with pytest.raises(ValueError, match="stiffness"):
        run_generalization(GeneralizationConfig(out=tmp_path / "x", stiffness=(7,)))


def test_servo_video_frames_show_the_goal_in_red(tmp_path):
    from deformernet.evaluation.video import ServoVideoConfig, servo_video

    cfg = ServoVideoConfig(out=tmp_path / "ep.gif", target_vertices=150)
    summary = servo_video(cfg, policy=lambda c, g: np.zeros(3))
    import imageio.v3 as iio

    frames = iio.imread(tmp_path / "ep.gif", index=None)
    assert frames.ndim == 4 and frames.shape[0] >= 1
    red = (frames[0][..., 0] > 200) & (frames[0][..., 1] < 80) & (frames[0][..., 2] < 80)
    assert red.sum() > 50  # goal points drawn
    assert summary["stop_reason"] == "no_progress_small_action"
