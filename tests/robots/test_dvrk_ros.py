"""The dVRK PSM driver against a rosbridge-protocol server started here on 127.0.0.1.

The server is a small websocket server speaking rosbridge's JSON ops (advertise, unadvertise,
subscribe, unsubscribe, publish) with a simulated PSM behind it: it publishes measured_cp at
100 Hz to subscribers and moves the tool to every servo_cp / move_cp it receives. Every loop is
bounded and the server stops itself after `lifetime_s`.
"""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest

pytest.importorskip("roslibpy")
from websockets.sync.server import serve  # noqa: E402

from deformernet.robots.dvrk_ros import (  # noqa: E402
    DvrkConfig,
    DvrkPsm,
    MotionRefused,
    pose_from_message,
)
from deformernet.robots.interface import Robot  # noqa: E402

START = np.array([0.01, -0.02, -0.10])


class RosbridgeServer:
    """rosbridge v2 JSON protocol over websockets, with a simulated PSM on /PSM1/*."""

    def __init__(self, publish_state: bool = True, lifetime_s: float = 30.0) -> None:
        self.publish_state = publish_state
        self.lifetime_s = lifetime_s
        self.position = START.copy()
        self.ops: list[dict] = []
        self.published: dict[str, list[dict]] = {}
        self.subscribed: set[str] = set()
        self.advertised: dict[str, str] = {}
        self.clients: list = []
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.server = serve(self._handle, "127.0.0.1", 0)
        self.port = self.server.socket.getsockname()[1]
        self._threads = [
            threading.Thread(target=self.server.serve_forever, daemon=True),
            threading.Thread(target=self._publish_loop, daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _handle(self, ws) -> None:
        with self.lock:
            self.clients.append(ws)
        try:
            for raw in ws:
                msg = json.loads(raw)
                with self.lock:
                    self.ops.append(msg)
                    op, topic = msg.get("op"), msg.get("topic")
                    if op == "subscribe":
                        self.subscribed.add(topic)
                    elif op == "unsubscribe":
                        self.subscribed.discard(topic)
                    elif op == "advertise":
                        self.advertised[topic] = msg["type"]
                    elif op == "unadvertise":
                        self.advertised.pop(topic, None)
                    elif op == "publish":
                        self.published.setdefault(topic, []).append(msg["msg"])
                        if topic in ("/PSM1/servo_cp", "/PSM1/move_cp"):
                            self.position = pose_from_message(msg["msg"])[0]
        except Exception:  # the client went away
            pass
        finally:
            with self.lock:
                self.clients.remove(ws)

    def _state(self) -> dict:
        x, y, z = self.position
        return {
            "header": {"frame_id": "PSM1_base"},
            "pose": {
                "position": {"x": x, "y": y, "z": z},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
        }

    def _publish_loop(self) -> None:
        t_end = time.monotonic() + self.lifetime_s
        while not self.done.is_set() and time.monotonic() < t_end:
            if self.publish_state:
                with self.lock:
                    out = []
                    if "/PSM1/measured_cp" in self.subscribed:
                        out.append(
                            {"op": "publish", "topic": "/PSM1/measured_cp", "msg": self._state()}
                        )
                    if "/PSM1/measured_js" in self.subscribed:
                        js = {"name": ["j1", "j2"], "position": [0.1, 0.2]}
                        out.append({"op": "publish", "topic": "/PSM1/measured_js", "msg": js})
                    clients = list(self.clients)
                for c in clients:
                    for m in out:
                        try:
                            c.send(json.dumps(m))
                        except Exception:
                            pass
            time.sleep(0.01)
        self.server.shutdown()

    def ops_of(self, op: str, topic: str) -> list[dict]:
        with self.lock:
            return [m for m in self.ops if m.get("op") == op and m.get("topic") == topic]

    def wait_for(self, cond, timeout: float = 3.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if cond():
                    return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        self.done.set()
        for t in self._threads:
            t.join(timeout=5)


@pytest.fixture
def server():
    s = RosbridgeServer()
    yield s
    s.close()


def config(port: int, **kw) -> DvrkConfig:
    kw.setdefault("rate_hz", 100.0)
    kw.setdefault("max_speed", 0.05)
    return DvrkConfig(port=port, connect_timeout_s=5.0, state_timeout_s=2.0, **kw)


def test_subscribe_publish_and_move(server):
    # a tolerance below float noise: move_tool returns only once the bridge reports the target
    with DvrkPsm(config(server.port, tolerance=1e-7)) as arm:
        assert isinstance(arm, Robot)
        assert server.wait_for(
            lambda: {"/PSM1/measured_cp", "/PSM1/measured_js"} <= server.subscribed
        )
        assert server.advertised["/PSM1/servo_cp"] == "geometry_msgs/PoseStamped"
        np.testing.assert_allclose(arm.tool_position(), START)
        arm.wait_for_state(newer_than=arm._pose_count)  # fresh messages keep coming
        delta = np.array([0.004, -0.003, 0.002])
        assert arm.move_tool(delta, time_limit=2.0) is True
        np.testing.assert_allclose(arm.tool_position(), START + delta, atol=1e-9)
        cmds = server.published["/PSM1/servo_cp"]
        # streamed: several setpoints at <= max_speed / rate_hz apart, the last one at the target
        assert len(cmds) >= 2
        pts = np.array([pose_from_message(m)[0] for m in cmds])
        np.testing.assert_allclose(pts[-1], START + delta, atol=1e-12)
        assert (
            np.linalg.norm(np.diff(np.vstack([START, pts]), axis=0), axis=1).max()
            <= 0.05 / 100 + 1e-9
        )
        assert cmds[-1]["pose"]["orientation"]["w"] == 1.0
        arm.close_jaw()
        arm.open_jaw()
        assert server.wait_for(lambda: len(server.published.get("/PSM1/jaw/move_jp", [])) == 2)
        assert server.published["/PSM1/jaw/move_jp"][1]["position"] == [0.8]
        assert arm.joint_positions().tolist() == [0.1, 0.2]
    # close(): hold, unsubscribe, unadvertise, disconnect
    assert server.wait_for(lambda: not server.subscribed and not server.advertised)
    assert server.published["/PSM1/hold"] == [{}]
    assert server.wait_for(lambda: not server.clients)


def test_move_cp_mode_and_custom_topics(server):
    cfg = config(server.port, command="move_cp", hold=None)
    with DvrkPsm(cfg) as arm:
        assert arm.move_tool(np.array([0.0, 0.0, 0.01]), time_limit=2.0)
    cmds = server.published["/PSM1/move_cp"]
    assert len(cmds) == 1
    np.testing.assert_allclose(pose_from_message(cmds[0])[0], START + [0, 0, 0.01])
    assert "/PSM1/hold" not in server.published


def test_refused_moves_are_not_sent(server):
    cfg = config(
        server.port,
        max_step=0.01,
        workspace_min=(-0.05, -0.05, -0.15),
        workspace_max=(0.05, 0.05, -0.095),
    )
    with DvrkPsm(cfg) as arm:
        with pytest.raises(MotionRefused, match="axis x exceeds dvrk.max_step 10 mm"):
            arm.move_tool(np.array([0.02, 0.0, 0.0]), 1.0)
        with pytest.raises(MotionRefused, match="outside the workspace box .* on axis z"):
            arm.move_tool(np.array([0.0, 0.0, 0.009]), 1.0)  # z -0.10 + 0.009 > -0.095
        assert "/PSM1/servo_cp" not in server.published  # nothing was sent
        assert not arm.stopped  # a refusal is not an emergency: the next valid move runs
        assert arm.move_tool(np.array([0.0, 0.0, -0.005]), 2.0)


def test_stop_path_holds_and_refuses_further_moves(server):
    arm = DvrkPsm(config(server.port))
    try:
        arm.stop()
        assert server.wait_for(lambda: len(server.published.get("/PSM1/hold", [])) == 1)
        # the measured pose is re-commanded so a streaming controller halts there
        assert server.wait_for(lambda: len(server.published.get("/PSM1/servo_cp", [])) == 1)
        np.testing.assert_allclose(
            pose_from_message(server.published["/PSM1/servo_cp"][0])[0], START
        )
        with pytest.raises(RuntimeError, match="stopped"):
            arm.move_tool(np.array([0.001, 0, 0]), 1.0)
    finally:
        arm.close()
    assert server.wait_for(lambda: not server.clients)


def test_ctrl_c_during_a_move_holds_and_reraises(server):
    arm = DvrkPsm(config(server.port, max_speed=0.001))  # slow: the move would take ~10 s
    real_send = arm._send
    calls = {"n": 0}

    def send(topic, p, q):  # Ctrl-C arrives while the 5th setpoint is being sent
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        real_send(topic, p, q)

    arm._send = send
    try:
        t = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            arm.move_tool(np.array([0.01, 0.0, 0.0]), time_limit=20.0)
        assert time.monotonic() - t < 2.0
        assert arm.stopped
        assert server.wait_for(lambda: len(server.published.get("/PSM1/hold", [])) == 1)
        # 4 setpoints, then the hold re-commands the measured pose: short of the target
        assert server.wait_for(lambda: len(server.published["/PSM1/servo_cp"]) == 5)
        last = pose_from_message(server.published["/PSM1/servo_cp"][-1])[0]
        assert last[0] < START[0] + 0.001
        with pytest.raises(RuntimeError, match="stopped"):
            arm.move_tool(np.array([0.001, 0, 0]), 1.0)
    finally:
        arm.close()
    assert server.wait_for(lambda: not server.clients)


def test_timeouts():
    # no server at all: the connection times out with one clear line
    silent = RosbridgeServer(publish_state=False)
    port = silent.port
    silent.close()
    with pytest.raises(RuntimeError, match=r"no rosbridge server at ws://127.0.0.1:\d+ within 1 s"):
        DvrkPsm(DvrkConfig(port=port, connect_timeout_s=1.0))
    # a server but no measured_cp messages: the state wait times out, the client disconnects
    silent = RosbridgeServer(publish_state=False)
    try:
        with pytest.raises(RuntimeError, match=r"no /PSM1/measured_cp message within 0.5 s"):
            DvrkPsm(DvrkConfig(port=silent.port, state_timeout_s=0.5))
        assert silent.wait_for(lambda: not silent.clients)
    finally:
        silent.close()


def test_move_that_does_not_arrive_returns_false(server):
    # streamed at 1 mm/s, 1 cm takes 10 s: with a 0.3 s limit the move stops short, False
    with DvrkPsm(config(server.port, max_speed=0.001)) as arm:
        t = time.monotonic()
        assert arm.move_tool(np.array([0.01, 0.0, 0.0]), time_limit=0.3) is False
        assert time.monotonic() - t < 1.5
        assert 0 <= arm.tool_position()[0] - START[0] < 0.002


def test_config_validation():
    with pytest.raises(ValueError, match="workspace_min"):
        DvrkConfig(workspace_min=(0, 0, 0)).validate()
    with pytest.raises(ValueError, match="must be below"):
        DvrkConfig(workspace_min=(0, 0, 0), workspace_max=(0, 1, 1)).validate()
    with pytest.raises(ValueError, match="max_step"):
        DvrkConfig(max_step=0).validate()
    assert DvrkConfig(arm="PSM2").topic("jaw/move_jp") == "/PSM2/jaw/move_jp"
    assert DvrkConfig().topic("/abs/topic") == "/abs/topic"


@pytest.mark.hardware
def test_real_psm_hardware():
    """Against a real dVRK: DEFORNERNET_ROSBRIDGE=host:port; reads the pose, moves nothing."""
    where = os.environ.get("DEFORMERNET_ROSBRIDGE")
    if not where:
        pytest.skip("set DEFORMERNET_ROSBRIDGE=host:port to test a real dVRK")
    host, _, port = where.partition(":")
    with DvrkPsm(DvrkConfig(host=host, port=int(port or 9090))) as arm:
        assert arm.tool_position().shape == (3,)


def test_servo_command_against_the_bridge_with_recorded_frames(server, tmp_path):
    """`servo --robot dvrk --camera recorded --calibration ... --view rerun`: config only."""
    pytest.importorskip("rerun")
    from deformernet.commands.realworld import ServoCommandConfig, run_servo
    from deformernet.control.servo import ServoConfig
    from deformernet.evaluation.view import read_recording
    from deformernet.geometry.io import Intrinsics, write_cloud
    from deformernet.robots.calibration import Calibration
    from deformernet.robots.cameras import Frame, SensorConfig

    k = Intrinsics(200.0, 200.0, 32.0, 24.0)
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 0.5]
    cal = Calibration(pose).save(tmp_path / "calibration.json")
    frames = tmp_path / "frames"
    for i in range(3):
        depth = np.full((48, 64), 400 + 10 * i, np.uint16)  # a wall 0.40 .. 0.42 m away
        Frame(depth, 0.001, k).save(frames / f"frame_{i:04d}.npz", pose)
    write_cloud(tmp_path / "goal.ply", np.random.default_rng(0).uniform(0, 0.05, (500, 3)) + 0.9)
    cfg = ServoCommandConfig(
        goal=tmp_path / "goal.ply",
        robot="dvrk",
        camera="recorded",
        calibration=cal,
        dvrk=config(
            server.port,
            max_step=0.005,
            tolerance=1e-7,
            workspace_min=(-0.1, -0.1, -0.2),
            workspace_max=(0.1, 0.1, 0.0),
        ),
        sensor=SensorConfig(recording=frames),
        out=tmp_path / "out",
        servo=ServoConfig(
            max_steps=2, patience=10, success_chamfer_paper=0.0, max_action=0.005, min_action=0.001
        ),
        view="rerun",
        view_out=tmp_path / "out" / "episode.rrd",
    )
    res = run_servo(cfg, policy=lambda cur, goal: np.array([0.004, 0.0, -0.002]))
    assert res["summary"]["steps"] == 2 and res["summary"]["stop_reason"] == "step_limit"
    np.testing.assert_allclose(
        res["tool_path_m"][-1], START + 2 * np.array([0.004, 0, -0.002]), atol=1e-9
    )
    # clouds are in the robot frame: the wall at camera z 0.40 m is at robot z 0.5 + 0.40
    obs = np.load(tmp_path / "out" / "clouds.npz")["observations"]
    np.testing.assert_allclose(obs[:, :, 2].mean(axis=1), [0.90, 0.91, 0.92], atol=1e-6)
    moves = json.loads((tmp_path / "out" / "moves.json").read_text())["moves"]
    assert [m["reached"] for m in moves] == [True, True]
    got = read_recording(cfg.view_out)
    assert sorted(got["/world/current"]["steps"]) == [0, 1, 2]
    # the arm was held and the connection closed at the end
    assert server.wait_for(lambda: not server.clients)
    assert server.published["/PSM1/hold"] == [{}]
