"""`--view rerun`: a 2-step servo episode logged by StepViewer and read back with Rerun's own
reader; the observer hook leaves the loop unchanged; rerun is not imported unless asked for."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rerun")

from deformernet.control.servo import ServoConfig, ShapeServo  # noqa: E402
from deformernet.evaluation.view import (  # noqa: E402
    ENTITIES,
    StepViewer,
    ViewOptions,
    make_viewer,
    read_recording,
)

RNG = np.random.default_rng(0)
BASE = RNG.uniform(-0.05, 0.05, size=(300, 3))


class PointRobot:
    def __init__(self) -> None:
        self.p = np.zeros(3)

    def tool_position(self) -> np.ndarray:
        return self.p.copy()

    def joint_positions(self) -> np.ndarray:
        return self.p.copy()

    def move_tool(self, delta: np.ndarray, time_limit: float) -> bool:
        self.p = self.p + delta
        return True


class RigidCamera:
    """The object moves rigidly with the tool."""

    def __init__(self, robot: PointRobot) -> None:
        self.robot = robot

    def object_cloud(self) -> np.ndarray:
        return BASE + self.robot.p


def episode(observer=None):
    robot = PointRobot()
    cfg = ServoConfig(max_steps=2, patience=10, success_chamfer_paper=0.0, cloud_points=128)
    servo = ShapeServo(
        lambda cur, goal: np.array([0.01, 0.0, 0.005]), robot, RigidCamera(robot), cfg, observer
    )
    return servo.run(BASE + [0.03, 0.0, 0.015])


def test_two_step_episode_recording_reads_back(tmp_path):
    out = tmp_path / "view" / "episode.rrd"
    viewer = make_viewer(ViewOptions(view="rerun", view_out=out), "servo")
    assert isinstance(viewer, StepViewer)
    try:
        rec = episode(viewer)
    finally:
        viewer.close()
    assert rec.steps == 2 and rec.stop_reason == "step_limit"
    got = read_recording(out)
    for e in ENTITIES + ("chamfer_mm",):
        assert f"/{e}" in got, f"{e} missing from {sorted(got)}"
    assert sorted(got["/world/current"]["steps"]) == [0, 1, 2]
    assert "Points3D:positions" in got["/world/current"]["columns"]
    assert sorted(got["/world/action"]["steps"]) == [0, 1, 2]  # a Clear at 0, arrows at 1 and 2
    assert "Arrows3D:vectors" in got["/world/action"]["columns"]
    assert sorted(got["/world/tool_path"]["steps"]) == [1, 2]
    assert got["/world/goal"]["steps"] == [0]
    # Chamfer over time: one value per observation, the loop's own numbers, in frame order
    ch = got["/chamfer_mm"]
    order = np.argsort(ch["frames"])
    np.testing.assert_allclose(np.asarray(ch["scalars"])[order], rec.chamfer_mm, rtol=1e-6)
    assert rec.chamfer_mm[-1] < rec.chamfer_mm[0]


def test_a_two_arm_episode_logs_both_tools_paths_and_moves(tmp_path):
    out = tmp_path / "two.rrd"
    viewer = StepViewer(out, "servo")
    tools = np.array([[0.0, 0.03, 0.05], [0.0, -0.03, 0.05]])
    move = np.array([[0.01, 0.0, 0.0], [0.0, 0.0, 0.01]])
    try:
        viewer.start(BASE)
        for i in range(3):
            viewer.step(i, BASE, None if i == 0 else move, tools + i * move, 1.0 - 0.1 * i)
    finally:
        viewer.close()
    got = read_recording(out)
    assert got["/world/tool"]["sizes"] == [2, 2, 2]  # both tools at every step
    assert got["/world/tool_path"]["sizes"] == [2, 2]  # one path per arm
    assert got["/world/action"]["sizes"] == [2, 2]  # one arrow per arm


def test_observer_does_not_change_the_episode(tmp_path):
    calls = []

    class Spy:
        def start(self, goal):
            calls.append(("start", goal.shape))

        def step(self, i, cloud, action, tool, chamfer):
            calls.append(("step", i, None if action is None else action.tolist()))

    a, b = episode(), episode(Spy())
    assert a.chamfer_mm == b.chamfer_mm and a.stop_reason == b.stop_reason
    np.testing.assert_array_equal(np.stack(a.tool_path), np.stack(b.tool_path))
    assert calls[0] == ("start", (128, 3))
    assert [c[1] for c in calls[1:]] == [0, 1, 2]
    assert calls[1][2] is None and calls[2][2] == [0.01, 0.0, 0.005]


def test_view_options_are_validated(tmp_path):
    assert make_viewer(ViewOptions(), "x") is None
    with pytest.raises(ValueError, match="--view-out needs --view rerun"):
        make_viewer(ViewOptions(view_out=tmp_path / "a.rrd"), "x")
    with pytest.raises(ValueError, match=r"must end in \.rrd"):
        make_viewer(ViewOptions(view="rerun", view_out=tmp_path / "a.gif"), "x")
    with pytest.raises(FileNotFoundError, match="no such recording"):
        read_recording(tmp_path / "none.rrd")


def test_no_rerun_or_ros_import_without_the_options():
    code = (
        "import sys; import deformernet.commands.realworld, deformernet.evaluation.view, "
        "deformernet.robots.cameras, deformernet.robots.dvrk_ros, deformernet.robots.calibration; "
        "bad = [m for m in ('rerun', 'roslibpy', 'pyk4a', 'pyrealsense2', 'twisted') "
        "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    # `deformernet --help` loads none of the new modules at all
    code = (
        "import sys; from deformernet.cli import main; main(['--help']); "
        "new = [m for m in sys.modules if m.startswith(('deformernet.robots', "
        "'deformernet.evaluation', 'rerun', 'roslibpy'))]; sys.exit(1 if new else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "calibrate" in r.stdout, r.stdout + r.stderr


def test_commands_take_the_view_options():
    import tyro

    from deformernet.commands.demo import DemoConfig
    from deformernet.commands.realworld import ServoCommandConfig
    from deformernet.evaluation.generalization import GeneralizationConfig
    from deformernet.evaluation.retraction import RetractConfig

    for cls in (DemoConfig, GeneralizationConfig, RetractConfig, ServoCommandConfig):
        cfg = tyro.cli(cls, args=["--view", "rerun", "--view-out", "run.rrd"])
        assert cfg.view == "rerun" and str(cfg.view_out) == "run.rrd", cls.__name__
        assert tyro.cli(cls, args=[]).view == "none"
