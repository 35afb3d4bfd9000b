"""A dVRK PSM as a `Robot`, over ROS through a rosbridge websocket (no ROS install on our side).

It speaks the dVRK's CRTK topics: it subscribes to `measured_cp` (tool pose) and `measured_js`
(joints), and commands Cartesian setpoints on `servo_cp` (streamed, speed-limited on our side) or
`move_cp` (one goal, the dVRK interpolates), and the jaw on `jaw/move_jp`. Motion limits are
enforced HERE, before anything is sent: a displacement larger than `max_step` on any axis, or a
target outside the workspace box, is refused with a `MotionRefused` error (never clipped), and
so is any tool rotation (the driver keeps the measured orientation). On Ctrl-C (or any error)
during a move the arm is told to hold its current pose and the connection is closed.

    pip install 'deformernet[ros]'
    # on the robot PC: roslaunch rosbridge_server rosbridge_websocket.launch  (port 9090)
    deformernet servo --robot dvrk --dvrk.host 192.168.0.10 --camera kinect \
        --calibration calibration.json --goal goal.ply --segment

Positions are in metres in the frame `measured_cp` is expressed in (the PSM base frame by
default), which the calibration's `camera_to_robot` maps camera clouds into.

Two PSMs (`--dvrk.arm2 PSM2`) are one `TwoArmRobot`, `DvrkPsmPair`: both arms on one rosbridge
connection, positions and moves in a common frame (each arm's `base_to_common`), each arm's
limits checked in its own frame plus a least distance between the two tool tips
(`min_tip_gap`) before anything is sent to either arm.
"""

from __future__ import annotations

import dataclasses
import math
import re
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np

from deformernet.config import COORDINATE, TIME_S, Range, unbounded
from deformernet.geometry.validation import check_vector
from deformernet.robots.calibration import check_transform
from deformernet.robots.interface import ToolsMove

TIP_GAP = 0.01
"""Default least distance (m) between the two PSMs' tool tips at a two-arm move's targets: the
simulator's instrument clearance (`sim.arms.CLEARANCE`), defined here so that the real-robot
driver does not import the simulator (and mujoco) for one number."""

ARM_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*")
"""A topic namespace as the dVRK names its arms (PSM1, PSM2, ...; ROS name characters only)."""


class MotionRefused(ValueError):
    """A commanded move broke a limit of `DvrkConfig` and was not sent."""


def transform_from_numbers(values: Any, option: str) -> np.ndarray:
    """The 4x4 rigid transform that 16 numbers (row by row) spell, checked as the calibration's
    (`calibration.check_transform`: orthonormal rotation, det +1, last row 0 0 0 1), or
    ValueError in one line naming `option`."""
    m = np.asarray(values, dtype=np.float64).reshape(-1)
    if m.size != 16:
        raise ValueError(f"{option}: expected 16 numbers (a 4x4 matrix, row by row), got {m.size}")
    return check_transform(m.reshape(4, 4), option)


@dataclass
class DvrkConfig:
    """Connection, topics and the safety limits of the dVRK PSM driver (`--robot dvrk`)."""

    host: str = "127.0.0.1"
    """The rosbridge server (robot PC)."""
    port: Annotated[int, Range(ge=1, le=65535)] = 9090
    arm: str = "PSM1"
    """Topic namespace: relative topic names below become /ARM/NAME."""
    measured_cp: str = "measured_cp"
    measured_js: str = "measured_js"
    servo_cp: str = "servo_cp"
    move_cp: str = "move_cp"
    jaw_move_jp: str = "jaw/move_jp"
    hold: str | None = "hold"
    """std_msgs/Empty topic that stops the arm where it is (dVRK 2.x); None: only re-command
    the measured pose on servo_cp."""
    pose_type: str = "geometry_msgs/PoseStamped"
    """Message type of the Cartesian topics (geometry_msgs/TransformStamped on older dVRK;
    for ROS 2 rosbridge, geometry_msgs/msg/PoseStamped)."""
    joint_type: str = "sensor_msgs/JointState"
    empty_type: str = "std_msgs/Empty"
    frame_id: str = ""
    """header.frame_id written in commands (the dVRK ignores it; logged for your bag files)."""
    command: Literal["servo_cp", "move_cp"] = "servo_cp"
    """servo_cp: we stream setpoints at `rate_hz`, at most `max_speed`; move_cp: one goal."""
    rate_hz: Annotated[float, Range(gt=0, le=10_000)] = 50.0
    max_speed: Annotated[float, Range(gt=0, le=1)] = 0.01
    """Tool speed of the streamed servo_cp path (m/s)."""
    max_step: Annotated[float, Range(gt=0, le=1)] = 0.02
    """Largest displacement per axis of one move (m); larger ones are refused. Keep
    --servo.max-action at or below it so the servo loop's own clip applies first."""
    workspace_min: Annotated[tuple[float, float, float] | None, COORDINATE] = None
    """Lower corner of the box the tool must stay in (m, measured_cp frame); None: no box."""
    workspace_max: Annotated[tuple[float, float, float] | None, COORDINATE] = None
    tolerance: Annotated[float, Range(gt=0, le=1)] = 0.003
    """A move has arrived when every axis is within this of the target (m; the paper's 3 mm)."""
    jaw_closed: Annotated[float, Range(ge=-3.2, le=3.2)] = 0.0
    """Jaw angle (rad) that holds the object."""
    jaw_open: Annotated[float, Range(ge=-3.2, le=3.2)] = 0.8
    connect_timeout_s: Annotated[float, TIME_S] = 5.0
    state_timeout_s: Annotated[float, TIME_S] = 2.0
    """How long to wait for a measured_cp message before giving up."""
    transport: Literal["twisted", "asyncio"] | None = None
    """roslibpy transport (None: its default)."""
    base_to_common: Annotated[
        tuple[float, ...] | None,
        unbounded("the entries of a 4x4 transform; checked as a rigid transform"),
    ] = None
    """Two arms: this arm's measured_cp frame in the pair's common frame, a 4x4 rigid transform
    as 16 numbers row by row (p_common = R p_arm + t); None: identity. Two-arm positions,
    displacements and the tip gap are in the common frame (the calibration's robot frame)."""
    arm2: str | None = None
    """A second PSM's topic namespace (e.g. PSM2): `--robot dvrk` then drives both arms as one
    two-arm robot on the same rosbridge, with the topics and limits of this config."""
    arm2_base_to_common: Annotated[
        tuple[float, ...] | None,
        unbounded("the entries of a 4x4 transform; checked as a rigid transform"),
    ] = None
    """`base_to_common` of the second arm; None: identity."""
    arm2_workspace_min: Annotated[tuple[float, float, float] | None, COORDINATE] = None
    """The second arm's workspace box in its own measured_cp frame (m); None: the same numbers
    as `workspace_min`/`workspace_max`."""
    arm2_workspace_max: Annotated[tuple[float, float, float] | None, COORDINATE] = None
    min_tip_gap: Annotated[float, Range(ge=0, le=1)] = TIP_GAP
    """Two arms: least distance (m) between the two tool tips at a move's targets, in the common
    frame; a move that would bring them closer is refused before either arm moves."""

    def validate(self) -> DvrkConfig:
        """This config, or ValueError in one line naming the first bad option."""
        for name in ("rate_hz", "max_speed", "max_step", "tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"dvrk.{name}: must be positive, got {getattr(self, name)}")
        if not 0 < self.port < 65536:
            raise ValueError(f"dvrk.port: {self.port} is not a TCP port")
        _check_box(self.workspace_min, self.workspace_max, "workspace")
        _check_arm_name(self.arm, "dvrk.arm")
        if not 0 <= self.min_tip_gap <= 1:
            raise ValueError(f"dvrk.min_tip_gap: must be in [0, 1] m, got {self.min_tip_gap}")
        if self.base_to_common is not None:
            transform_from_numbers(self.base_to_common, "dvrk.base_to_common")
        if self.arm2 is None:
            for name in ("arm2_base_to_common", "arm2_workspace_min", "arm2_workspace_max"):
                if getattr(self, name) is not None:
                    raise ValueError(f"dvrk.{name}: only a second arm uses it; give dvrk.arm2")
            return self
        _check_arm_name(self.arm2, "dvrk.arm2")
        if self.arm2 == self.arm:
            raise ValueError(
                f"dvrk.arm2: {self.arm2} is dvrk.arm already; name the other PSM (e.g. PSM2)"
            )
        _check_box(self.arm2_workspace_min, self.arm2_workspace_max, "arm2_workspace")
        if self.arm2_base_to_common is not None:
            transform_from_numbers(self.arm2_base_to_common, "dvrk.arm2_base_to_common")
        return self

    def topic(self, name: str) -> str:
        return name if name.startswith("/") else f"/{self.arm}/{name}"

    def base_transform(self) -> np.ndarray:
        """`base_to_common` as a 4x4 matrix (identity when None)."""
        if self.base_to_common is None:
            return np.eye(4)
        return transform_from_numbers(self.base_to_common, "dvrk.base_to_common")

    def first_arm(self) -> DvrkConfig:
        """This config without its second arm: the config of arm 0 of a pair."""
        return dataclasses.replace(
            self,
            arm2=None,
            arm2_base_to_common=None,
            arm2_workspace_min=None,
            arm2_workspace_max=None,
        )

    def second_arm(self) -> DvrkConfig:
        """The config of the second arm (`arm2`): this one's connection, topics and limits, with
        its own namespace, `arm2_base_to_common` and box (`arm2_workspace_*` if given)."""
        if self.arm2 is None:
            raise ValueError("dvrk.arm2: no second arm configured (give e.g. --dvrk.arm2 PSM2)")
        own_box = self.arm2_workspace_min is not None
        return dataclasses.replace(
            self.first_arm(),
            arm=self.arm2,
            base_to_common=self.arm2_base_to_common,
            workspace_min=self.arm2_workspace_min if own_box else self.workspace_min,
            workspace_max=self.arm2_workspace_max if own_box else self.workspace_max,
        )


def _check_box(lo: Any, hi: Any, name: str) -> None:
    if (lo is None) != (hi is None):
        raise ValueError(f"dvrk: give both {name}_min and {name}_max, or neither")
    if lo is not None and np.any(np.asarray(lo) >= np.asarray(hi)):
        raise ValueError(f"dvrk: {name}_min {lo} must be below {name}_max {hi}")


def _check_arm_name(name: str, option: str) -> None:
    if not ARM_NAME.fullmatch(name):
        raise ValueError(
            f"{option}: {name!r} is not a topic namespace (letters, digits, _ and /; e.g. PSM2)"
        )


def pose_from_message(msg: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), quaternion xyzw (4,)) from a PoseStamped, Pose or TransformStamped."""
    if "pose" in msg:
        p, q = msg["pose"]["position"], msg["pose"]["orientation"]
    elif "transform" in msg:
        p, q = msg["transform"]["translation"], msg["transform"]["rotation"]
    elif "position" in msg:
        p, q = msg["position"], msg["orientation"]
    else:
        raise ValueError(f"measured_cp: not a pose message (keys {sorted(msg)})")
    return (
        np.array([p["x"], p["y"], p["z"]], dtype=np.float64),
        np.array([q["x"], q["y"], q["z"], q["w"]], dtype=np.float64),
    )


def pose_message(pose_type: str, frame_id: str, p: np.ndarray, q: np.ndarray) -> dict[str, Any]:
    header = {"frame_id": frame_id}
    xyz = {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
    quat = {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}
    if "TransformStamped" in pose_type:
        return {"header": header, "transform": {"translation": xyz, "rotation": quat}}
    return {"header": header, "pose": {"position": xyz, "orientation": quat}}


def _roslibpy() -> Any:
    """roslibpy (the `ros` extra), or one line saying how to install it."""
    from deformernet.robots.cameras import require_extra

    return require_extra("roslibpy", "ros")


def connect(roslibpy: Any, cfg: DvrkConfig) -> Any:
    """A running `roslibpy.Ros` client to `cfg`'s rosbridge server, or RuntimeError (one line)
    once `connect_timeout_s` has passed (the client is then stopped, not left retrying)."""
    ros = roslibpy.Ros(cfg.host, cfg.port, transport=cfg.transport)
    try:
        ros.run(timeout=cfg.connect_timeout_s)
    except Exception as exc:
        disconnect(ros)
        raise RuntimeError(
            f"dvrk: no rosbridge server at ws://{cfg.host}:{cfg.port} within "
            f"{cfg.connect_timeout_s:g} s ({type(exc).__name__})"
        ) from exc
    return ros


def disconnect(ros: Any) -> None:
    """Close a rosbridge client and stop it reconnecting (it retries forever by default)."""
    stop_trying = getattr(getattr(ros, "factory", None), "stopTrying", None)
    if callable(stop_trying):
        stop_trying()
    try:
        ros.close()
    except Exception:  # already gone
        pass


class DvrkPsm:
    """`Robot` for a dVRK PSM through rosbridge. `close()` holds the arm and disconnects.

    `ros`: a connected client to share (`DvrkPsmPair`: both arms on one connection); the arm
    then uses it and leaves it open at `close()`, its owner disconnects it."""

    def __init__(self, config: DvrkConfig | None = None, *, ros: Any | None = None) -> None:
        self.config = (config or DvrkConfig()).validate()
        self.roslibpy = _roslibpy()
        cfg = self.config
        self._lock = threading.Lock()
        self._pose: tuple[np.ndarray, np.ndarray] | None = None
        self._pose_time = 0.0
        self._pose_count = 0
        self._joints: np.ndarray | None = None
        self.stopped = False
        self.closed = False
        self._owns_ros = ros is None
        self.ros = connect(self.roslibpy, cfg) if ros is None else ros
        r = self.roslibpy
        self._sub_cp = r.Topic(self.ros, cfg.topic(cfg.measured_cp), cfg.pose_type)
        self._sub_js = r.Topic(self.ros, cfg.topic(cfg.measured_js), cfg.joint_type)
        self._pub_servo = r.Topic(self.ros, cfg.topic(cfg.servo_cp), cfg.pose_type)
        self._pub_move = r.Topic(self.ros, cfg.topic(cfg.move_cp), cfg.pose_type)
        self._pub_jaw = r.Topic(self.ros, cfg.topic(cfg.jaw_move_jp), cfg.joint_type)
        self._pub_hold = (
            None if cfg.hold is None else r.Topic(self.ros, cfg.topic(cfg.hold), cfg.empty_type)
        )
        self._sub_cp.subscribe(self._on_pose)
        self._sub_js.subscribe(self._on_joints)
        for t in self._publishers():
            t.advertise()
        try:
            self.wait_for_state()
        except RuntimeError:
            self.close()
            raise

    # -- incoming state ---------------------------------------------------------------------------
    def _on_pose(self, msg: dict[str, Any]) -> None:
        try:
            pose = pose_from_message(msg)
        except (KeyError, TypeError, ValueError):
            return  # a malformed message is ignored; wait_for_state times out if none is good
        with self._lock:
            self._pose, self._pose_time = pose, time.monotonic()
            self._pose_count += 1

    def _on_joints(self, msg: dict[str, Any]) -> None:
        try:
            q = np.asarray(msg["position"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            return
        with self._lock:
            self._joints = q

    def _publishers(self) -> list[Any]:
        pubs = [self._pub_servo, self._pub_move, self._pub_jaw]
        return pubs + ([self._pub_hold] if self._pub_hold is not None else [])

    def wait_for_state(self, newer_than: int = 0, timeout: float | None = None) -> int:
        """Block until a measured_cp message (the `newer_than`-th + 1) arrives; its count."""
        timeout = self.config.state_timeout_s if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                n = self._pose_count
            if n > newer_than:
                return n
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"dvrk: no {self.config.topic(self.config.measured_cp)} message within "
                    f"{timeout:g} s (is the arm's console running and the topic name right?)"
                )
            time.sleep(0.005)

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            if self._pose is None:
                raise RuntimeError("dvrk: no tool pose received yet")
            p, q = self._pose
            return p.copy(), q.copy()

    # -- the Robot protocol ----------------------------------------------------------------------
    def tool_position(self) -> np.ndarray:
        return self.pose()[0]

    def joint_positions(self) -> np.ndarray:
        with self._lock:
            return np.zeros(0) if self._joints is None else self._joints.copy()

    def check_move(self, current: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """The target of a move (this arm's frame), or `MotionRefused` naming the arm and the
        broken limit."""
        cfg = self.config
        big = np.abs(delta) > cfg.max_step + 1e-12
        if big.any():
            raise MotionRefused(
                f"dvrk {cfg.arm}: refused a move of {np.round(delta * 1000, 1).tolist()} mm: axis "
                f"{'xyz'[int(np.argmax(big))]} exceeds dvrk.max_step {cfg.max_step * 1000:g} mm"
            )
        target = current + delta
        if cfg.workspace_min is not None:
            lo, hi = np.asarray(cfg.workspace_min), np.asarray(cfg.workspace_max)
            out = (target < lo) | (target > hi)
            if out.any():
                raise MotionRefused(
                    f"dvrk {cfg.arm}: refused a move to {np.round(target, 4).tolist()} m: outside "
                    f"the workspace box {list(cfg.workspace_min)} .. {list(cfg.workspace_max)} "
                    f"on axis {'xyz'[int(np.argmax(out))]}"
                )
        return target

    def rotation_refusal(self) -> str:
        """This driver keeps the measured orientation: a move with a rotation is refused."""
        return (
            "dvrk: refused a tool rotation: this driver moves the tool in translation only "
            "(it keeps the measured orientation)"
        )

    def two_arm_refusal(self) -> str:
        """This driver commands one PSM: a two-arm policy is refused before anything is sent."""
        return "dvrk: refused a two-arm move: this driver commands one PSM (it has no move_tools)"

    def move_tool(
        self, delta: np.ndarray, time_limit: float, rotation: np.ndarray | None = None
    ) -> bool:
        """Move the tool tip by `delta` (m), keeping its orientation; True once within tolerance.
        A `rotation` is refused (`MotionRefused`, `rotation_refusal`) before anything is sent."""
        if rotation is not None:
            raise MotionRefused(self.rotation_refusal())
        if self.stopped or self.closed:
            raise RuntimeError("dvrk: the arm was stopped; reconnect to move again")
        d = check_vector(delta, "tool displacement")
        cfg = self.config
        start, quat = self.pose()
        target = self.check_move(start, d)
        try:
            t0 = time.monotonic()
            if cfg.command == "move_cp":
                self._send(self._pub_move, target, quat)
            else:
                steps = max(1, math.ceil(np.linalg.norm(d) / (cfg.max_speed / cfg.rate_hz)))
                for k in range(1, steps + 1):
                    if time.monotonic() - t0 > time_limit:
                        break
                    self._send(self._pub_servo, start + d * (k / steps), quat)
                    time.sleep(1.0 / cfg.rate_hz)
            while True:
                if np.all(np.abs(self.tool_position() - target) <= cfg.tolerance):
                    return True
                if time.monotonic() - t0 > time_limit:
                    return False
                time.sleep(1.0 / cfg.rate_hz)
        except BaseException:  # Ctrl-C or a lost connection mid-move: hold where it is
            self.stop()
            raise

    def _send(self, topic: Any, p: np.ndarray, q: np.ndarray) -> None:
        msg = pose_message(self.config.pose_type, self.config.frame_id, p, q)
        topic.publish(self.roslibpy.Message(msg))

    # -- jaw ---------------------------------------------------------------------------------------
    def set_jaw(self, angle: float) -> None:
        if self.stopped or self.closed:
            raise RuntimeError("dvrk: the arm was stopped; reconnect to move again")
        msg = {"name": ["jaw"], "position": [float(angle)]}
        self._pub_jaw.publish(self.roslibpy.Message(msg))

    def open_jaw(self) -> None:
        self.set_jaw(self.config.jaw_open)

    def close_jaw(self) -> None:
        self.set_jaw(self.config.jaw_closed)

    # -- stopping ----------------------------------------------------------------------------------
    def stop(self) -> None:
        """Emergency stop: hold the measured pose (and `hold`), refuse any further move."""
        if self.closed:
            return
        self.stopped = True
        try:
            if self._pub_hold is not None:
                self._pub_hold.publish(self.roslibpy.Message({}))
            if self._pose is not None:
                p, q = self.pose()
                self._send(self._pub_servo, p, q)
        except Exception:  # the connection may be what failed; closing still follows
            pass

    def close(self) -> None:
        """Hold the arm where it is, then unsubscribe, unadvertise and disconnect."""
        if self.closed:
            return
        if not self.stopped:
            self.stop()
        self.closed = True
        try:
            self._sub_cp.unsubscribe()
            self._sub_js.unsubscribe()
            for t in self._publishers():
                t.unadvertise()
        finally:
            self._give_up()

    def _give_up(self) -> None:
        """Disconnect (a connection of its own; a shared one is its owner's to close)."""
        if self._owns_ros:
            disconnect(self.ros)

    def __enter__(self) -> DvrkPsm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_pair(first: DvrkConfig, second: DvrkConfig) -> None:
    """ValueError in one line when two (valid) arm configs cannot make a pair: the same arm
    twice (the same measured_cp topic on the same server), or arms that would not move in step
    (another `command` or `rate_hz`)."""
    if _same_server(first, second) and first.topic(first.measured_cp) == second.topic(
        second.measured_cp
    ):
        raise ValueError(
            f"dvrk.arm2: both arms read {first.topic(first.measured_cp)}; name the other PSM "
            "(e.g. PSM2)"
        )
    for name in ("command", "rate_hz"):
        if getattr(first, name) != getattr(second, name):
            raise ValueError(
                f"dvrk.{name}: the two arms move in step and need the same one, got "
                f"{getattr(first, name)!r} ({first.arm}) and {getattr(second, name)!r} "
                f"({second.arm})"
            )


def _same_server(a: DvrkConfig, b: DvrkConfig) -> bool:
    return (a.host, a.port, a.transport) == (b.host, b.port, b.transport)


class DvrkPsmPair:
    """`TwoArmRobot` for two dVRK PSMs through rosbridge (arm 0: `first`, arm 1: `second`).

    Both arms share one rosbridge connection when their configs name the same server (two
    otherwise). Positions and displacements are in the common frame: each arm's measured_cp
    frame maps into it by its `base_to_common`. A two-arm move is checked whole before
    anything is sent: each arm's own limits (`DvrkPsm.check_move`, in its own frame) and the
    distance between the two tool tips at the targets (the larger `min_tip_gap` of the two
    configs); a failed check raises `MotionRefused` (one line naming the arm and the rule)
    and neither arm moves. Ctrl-C or an error on either arm during a move holds both.
    """

    def __init__(self, first: DvrkConfig, second: DvrkConfig) -> None:
        configs = (first.validate(), second.validate())
        check_pair(*configs)
        self.configs = configs
        self.min_tip_gap = max(c.min_tip_gap for c in configs)
        """Least distance (m) between the tool tips at a move's targets (common frame)."""
        self._to_common = tuple(c.base_transform() for c in configs)
        self.roslibpy = _roslibpy()
        self.closed = False
        shared = _same_server(*configs)
        self.ros = connect(self.roslibpy, configs[0]) if shared else None
        """The shared rosbridge client (None: each arm has its own)."""
        arms: list[DvrkPsm] = []
        try:
            for c in configs:
                arms.append(DvrkPsm(c, ros=self.ros))
        except BaseException:
            for arm in arms:
                arm.close()
            if self.ros is not None:
                disconnect(self.ros)
            raise
        self.arms: tuple[DvrkPsm, DvrkPsm] = (arms[0], arms[1])

    @classmethod
    def from_config(cls, config: DvrkConfig) -> DvrkPsmPair:
        """The pair of `config.arm` and `config.arm2` (`DvrkConfig.first_arm`/`second_arm`)."""
        config.validate()
        return cls(config.first_arm(), config.second_arm())

    @property
    def stopped(self) -> bool:
        """Either arm was stopped: the pair refuses any further move."""
        return any(arm.stopped for arm in self.arms)

    # -- frames ----------------------------------------------------------------------------------
    def _common(self, a: int, p: np.ndarray) -> np.ndarray:
        t = self._to_common[a]
        return t[:3, :3] @ p + t[:3, 3]

    def _own_delta(self, a: int, d: np.ndarray) -> np.ndarray:
        return self._to_common[a][:3, :3].T @ d

    def _tip_gap(self) -> float:
        p = self.tool_positions()
        return float(np.linalg.norm(p[0] - p[1]))

    # -- the TwoArmRobot protocol ----------------------------------------------------------------
    def tool_positions(self) -> np.ndarray:
        """Both tool tips (2, 3), arm 0's then arm 1's, in the common frame, metres."""
        return np.stack([self._common(a, arm.tool_position()) for a, arm in enumerate(self.arms)])

    def tool_position(self) -> np.ndarray:
        """Arm 0's tool tip in the common frame."""
        return self._common(0, self.arms[0].tool_position())

    def joint_positions(self) -> np.ndarray:
        """Both arms' joints, arm 0's then arm 1's, for logging."""
        return np.concatenate([arm.joint_positions() for arm in self.arms])

    def rotation_refusal(self) -> str:
        """This driver keeps the measured orientations: a move with a rotation is refused."""
        return (
            "dvrk: refused a tool rotation: this driver moves the tools in translation only "
            "(it keeps the measured orientations)"
        )

    def two_arm_refusal(self) -> None:
        """None: this robot moves two tools."""
        return None

    def move_tool(
        self, delta: np.ndarray, time_limit: float, rotation: np.ndarray | None = None
    ) -> bool:
        """Move arm 0's tool by `delta` (m, common frame) while arm 1 holds, with the pair's
        checks (`move_tools`); True once within tolerance. A `rotation` is refused."""
        if rotation is not None:
            raise MotionRefused(self.rotation_refusal())
        d = check_vector(delta, "tool displacement")
        return self.move_tools(np.stack([d, np.zeros(3)]), time_limit).reached[0]

    def check_moves(self, deltas: np.ndarray) -> np.ndarray:
        """Both arms' targets in the common frame (2, 3) for a move by `deltas` (2, 3; m, common
        frame), or `MotionRefused` naming the arm and the rule: each arm's own limits (in its
        own frame), then the distance between the tool tips at the targets."""
        return self._plan(deltas)[2]

    def _plan(
        self, deltas: np.ndarray
    ) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
        """(each arm's measured pose, targets in the arms' own frames, targets in the common
        frame) of a checked move; `check_moves` says what is checked."""
        d = np.asarray(deltas, dtype=np.float64)
        if d.shape != (2, 3):
            raise ValueError(f"tool displacements: one (3,) per arm, (2, 3), got {d.shape}")
        poses = [arm.pose() for arm in self.arms]
        own = []
        for a, arm in enumerate(self.arms):
            check_vector(d[a], f"arm {a} ({arm.config.arm}) tool displacement")
            own.append(arm.check_move(poses[a][0], self._own_delta(a, d[a])))
        targets = np.stack(own)
        common = np.stack([self._common(a, targets[a]) for a in (0, 1)])
        gap = float(np.linalg.norm(common[0] - common[1]))
        if gap < self.min_tip_gap - 1e-12:
            names = " and ".join(arm.config.arm for arm in self.arms)
            raise MotionRefused(
                f"dvrk {names}: refused a two-arm move: the tool tips would be "
                f"{gap * 1000:.1f} mm apart at the targets, closer than dvrk.min_tip_gap "
                f"{self.min_tip_gap * 1000:g} mm"
            )
        return poses, targets, common

    def move_tools(self, deltas: np.ndarray, time_limit: float) -> ToolsMove:
        """Move both tools together, arm `a` by `deltas[a]` (2, 3; m, common frame), keeping
        their orientations, until both are within their tolerance or at `time_limit`.

        Checked whole first (`check_moves`): a refused move sends nothing to either arm. An arm
        whose displacement is zero is sent nothing (it holds). `servo_cp` streams both arms'
        setpoints in step, each arm no faster than its `max_speed`. `blocked` is always False
        (a move the tip gap forbids is refused instead); `min_gap` is the least measured
        distance between the tips during the move (m)."""
        if self.stopped or self.closed:
            raise RuntimeError("dvrk: the arms were stopped; reconnect to move again")
        d = np.asarray(deltas, dtype=np.float64)
        poses, targets, _ = self._plan(d)
        own = [targets[a] - poses[a][0] for a in (0, 1)]
        moving = [a for a in (0, 1) if np.any(d[a] != 0)]
        first = self.configs[0]
        rate = first.rate_hz
        min_gap = self._tip_gap()
        try:
            t0 = time.monotonic()
            if first.command == "move_cp":
                for a in moving:
                    self.arms[a]._send(self.arms[a]._pub_move, targets[a], poses[a][1])
            else:
                steps = max(
                    [1]
                    + [
                        math.ceil(np.linalg.norm(own[a]) / (self.configs[a].max_speed / rate))
                        for a in moving
                    ]
                )
                for k in range(1, steps + 1):
                    if time.monotonic() - t0 > time_limit:
                        break
                    for a in moving:
                        p = poses[a][0] + own[a] * (k / steps)
                        self.arms[a]._send(self.arms[a]._pub_servo, p, poses[a][1])
                    time.sleep(1.0 / rate)
                    min_gap = min(min_gap, self._tip_gap())
            while True:
                min_gap = min(min_gap, self._tip_gap())
                reached = tuple(
                    bool(np.all(np.abs(arm.tool_position() - targets[a]) <= arm.config.tolerance))
                    for a, arm in enumerate(self.arms)
                )
                if all(reached) or time.monotonic() - t0 > time_limit:
                    return ToolsMove((reached[0], reached[1]), False, min_gap)
                time.sleep(1.0 / rate)
        except BaseException:  # Ctrl-C, or either arm's connection lost: hold both
            self.stop()
            raise

    # -- stopping ----------------------------------------------------------------------------------
    def stop(self) -> None:
        """Emergency stop of both arms (each holds its measured pose); no further move."""
        for arm in self.arms:
            arm.stop()

    def close(self) -> None:
        """Hold both arms where they are, release their topics, then disconnect."""
        if self.closed:
            return
        self.closed = True
        for arm in self.arms:  # both hold before either is released (once: a stop held them)
            if not arm.stopped:
                arm.stop()
        try:
            for arm in self.arms:
                try:
                    arm.close()
                except Exception:  # the other arm is still released
                    pass
        finally:
            if self.ros is not None:
                disconnect(self.ros)

    def __enter__(self) -> DvrkPsmPair:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = [
    "TIP_GAP",
    "DvrkConfig",
    "DvrkPsm",
    "DvrkPsmPair",
    "MotionRefused",
    "check_pair",
    "connect",
    "disconnect",
    "pose_from_message",
    "pose_message",
    "transform_from_numbers",
]
