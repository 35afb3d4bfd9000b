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
