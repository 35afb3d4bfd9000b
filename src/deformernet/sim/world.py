"""SimWorld: one object, the PSM and the camera behind a small, simulator-free interface."""

from __future__ import annotations

import copy
import importlib
import inspect
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Annotated, Literal

import mujoco
import numpy as np

from deformernet.config import POSITIVE, SEED, TIME_S, Range, option_errors
from deformernet.geometry import fuse_clouds, resample_cloud
from deformernet.geometry.rotation import rotation_vector
from deformernet.geometry.validation import check_vector
from deformernet.sim.arms import CLEARANCE, JAW_RADIUS, instrument_gap, sample_target_pairs
from deformernet.sim.camera import DepthCamera
from deformernet.sim.objects import ObjectSpec
from deformernet.sim.robot import (
    PSM,
    PSMConfig,
    ResolvedRateController,
    SecondPSMConfig,
    check_rotation,
    pose_option_errors,
)
from deformernet.sim.scene import BuiltScene, SceneConfig, build_scene, look_at_xyaxes
from deformernet.sim.viewpoints import (
    CameraEnvelope,
    Viewpoint,
    degenerate_reason,
    sample_viewpoint,
)

_BAD_STATE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


class SimulationDiverged(RuntimeError):
    """The physics produced NaN or exploding velocities; the message says where and when."""


@dataclass
class WorldConfig:
    scene: SceneConfig = field(default_factory=SceneConfig)
    robot: PSMConfig = field(default_factory=PSMConfig)
    settle_time: Annotated[float, Range(ge=0, le=1e6)] = 1.0
    """Longest time the object is left to come to rest after reset."""
    settle_speed: Annotated[float, POSITIVE] = 0.002
    """The object counts as at rest when no vertex moves faster than this (m/s)."""
    move_tolerance: Annotated[float, Range(gt=0, le=1)] = 0.003
    """move_tool stops when every axis of the tool is within this of the target (m)."""
    fine_move_tolerance: Annotated[float | None, Range(gt=0, le=1)] = 0.0005
    """Servo moves (`robots.sim.SimRobot.move_tool`) stop within a third of the move's largest
    axis, but never tighter than this nor looser than `move_tolerance` (m): a small move is then
    made, and made to a third of its size, as a real arm's controller would (at `move_tolerance`
    alone a move under it on every axis is not made at all). None: `move_tolerance` for every
    move. Goals and data generation keep `move_tolerance`. 0.5 mm is the one bound measured:
    with the chamfer stop (`control.fine`) it raised success at 0.1 on fresh seeds
    (docs/performance.md); tighter or looser bounds were not compared."""
    move_time_limit: Annotated[float, TIME_S] = 3.0
    hold_time: Annotated[float, Range(ge=0, le=1e6)] = 0.5
    """Time the tool holds still after reaching a target, so the object settles."""
    hold_until_still: bool = False
    """End the hold early once no vertex moves faster than `settle_speed` (checked every 10
    steps, `hold_time` stays the longest hold); False holds the full `hold_time` (legacy)."""
    control_period: Annotated[float | None, Range(gt=0, le=10)] = None
    """Resolved-rate update period (s, a multiple of the physics step); between updates the tool
    moves on the commanded joint velocity, interpolated per step. None updates at every physics
    step (legacy)."""
    max_vertex_speed: Annotated[float, POSITIVE] = 20.0
    """Any vertex faster than this (m/s) is treated as a diverged simulation."""
    cloud_points: Annotated[int, Range(ge=8, le=1_000_000)] = 1024
    max_grasp_distance: Annotated[float, Range(gt=0, le=1)] = 0.012
    """A manipulation point farther than this from the object surface is rejected (m)."""
    viewpoints: Literal["fixed", "envelope", "beyond-envelope"] = "fixed"
    """fixed: the configured `scene.camera`; envelope: the camera's pose and intrinsics drawn
    per episode from `envelope` (seeded by the reset seed; `sim.viewpoints`), replacing the
    configured pose, intrinsics and jitter; beyond-envelope: drawn with the elevation, distance
    or field of view outside it (where training never looked)."""
    envelope: CameraEnvelope = field(default_factory=CameraEnvelope)
    """Where a drawn camera may stand (used with `viewpoints` envelope or beyond-envelope)."""
    viewpoint_seed: Annotated[int | None, SEED] = None
    """Seed of the drawn camera; None draws from each reset's seed (a new pose per episode),
    a number keeps one pose (azimuth, elevation, distance, roll, intrinsics about each object's
    centre) for every episode."""
    scene_builder: str | None = None
    """'module:function' building a custom scene as `function(params, SceneConfig) -> BuiltScene`
    (e.g. 'deformernet.sim.retraction_scene:build_retraction_scene'); None = `build_scene`."""
    full_tool_pose: bool = False
    """The tool body takes the PSM's full pose, wrist included (`PSM.tool_pose`), so a grasp
    holds orientation and `move_tool_pose` can turn it; False orients the tool body along the
    RCM-to-tip line (legacy, what the shipped models were trained on)."""
    move_angle_tolerance_deg: Annotated[float | None, Range(gt=0, le=180)] = None
    """`move_tool_pose` stops when the tool rotation is within this of the target (degrees);
    None: 1 degree."""
    arms: Annotated[int, Range(ge=1, le=2)] = 1
    """1: one PSM (what every dataset and shipped model was made with); 2: also `robot2`, with
    its own tool body and grasp constraints, addressed by `arm=1` (docs/simulation.md, "Two
    arms")."""
    robot2: SecondPSMConfig = field(default_factory=SecondPSMConfig)
    """The second arm (used with `arms` 2); by default mirrored to the object's other end."""
    arm_clearance: Annotated[float, Range(ge=0, le=1)] = CLEARANCE
    """Two arms: the smallest gap (m) allowed between the two instruments, each the segment from
    its RCM to its tip thickened by `jaw_radius`; moves that would go closer are refused."""
    jaw_radius: Annotated[float, Range(ge=0, le=0.1)] = JAW_RADIUS
    """Two arms: radius (m) of each instrument around its RCM-to-tip segment."""


@dataclass
class Observation:
    organized: np.ndarray
    """H x W x 3 world coordinates, zero off the object."""
    mask: np.ndarray
    tool_position: np.ndarray
    joint_positions: np.ndarray
    surface_vertices: np.ndarray
    """True positions of every surface vertex of the object mesh."""
    raw_cloud: np.ndarray
    """Every object pixel's point before sampling."""
    cloud_points: int = 1024
    _raw: np.ndarray | None = field(default=None, repr=False, compare=False)
    _cloud: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def cloud(self) -> np.ndarray:
        """Object-only partial-view cloud, FPS'd to `cloud_points` (float32, world frame).

        Sampled on first use (from the float64 pixels): callers that only need `raw_cloud`,
        like the servo loop whose policy resamples it itself, skip the FPS.
        """
        if self._cloud is None:
            raw = self.raw_cloud if self._raw is None else self._raw
            self._cloud = resample_cloud(raw, self.cloud_points)
        return self._cloud


@dataclass
class MoveResult:
    reached: bool
    time: float
    error: np.ndarray
    checkpoints: list[dict]
    blocked: bool = False
    """Two arms: the move stopped where going on would have brought the instruments closer than
    `arm_clearance`."""


@dataclass
class ArmsMoveResult:
    """The outcome of a two-arm move (`SimWorld.move_tools_to`), per arm where it differs."""

    reached: tuple[bool, bool]
    """Each arm within tolerance of its target (an arm without a target counts as reached)."""
    time: float
    errors: np.ndarray
    """2 x 3: target minus tip position per arm (zero for an arm without a target)."""
    checkpoints: list[dict]
    blocked: bool
    """The move stopped where going on would have brought the instruments closer than
    `arm_clearance`."""
    min_gap: float
    """Smallest gap (m) between the two instruments over every physics step of the move."""


def resolve_scene_builder(name: str | None) -> Callable[[ObjectSpec, SceneConfig], BuiltScene]:
    """The scene-building function named by `WorldConfig.scene_builder` ('module:function')."""
    if name is None:
        return build_scene
    module, _, func = str(name).partition(":")
    if not module or not func:
        raise ValueError(f"scene_builder: expected 'module:function', got {name!r}")
    try:
        return getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"scene_builder: cannot load {name!r} ({exc})") from exc


class SimWorld:
    """Reset an object, grasp it, move the tool, observe; the env and data layers use only this."""

    def __init__(self, config: WorldConfig | None = None) -> None:
        self.config = config or WorldConfig()
        if self.config.viewpoints not in ("fixed", "envelope", "beyond-envelope"):
            raise ValueError(
                "world.viewpoints: choose fixed, envelope or beyond-envelope, got "
                f"{self.config.viewpoints!r}"
            )
        if self.config.viewpoints != "fixed":
            self.config.envelope.validate()
            if self.config.scene.cameras != 1:
                raise ValueError(
                    "--world.scene.cameras 2: the two cameras are the configured ones; a drawn "
                    "camera (--world.viewpoints envelope) replaces only one, use --world.scene."
                    "cameras 1 with it"
                )
        cp = self.config.control_period
        if cp is not None and not (isinstance(cp, int | float) and math.isfinite(cp) and cp > 0):
            raise ValueError(f"control_period: must be positive seconds or None, got {cp!r}")
        self._check_pose_options()
        self._check_arm_options()
        self.psm = PSM(self.config.robot)
        self.controller = ResolvedRateController(self.psm)
        two = self.config.arms == 2
        self.psm2: PSM | None = PSM(self.config.robot2) if two else None
        """The second arm's kinematics (`arms` 2), else None."""
        self.controller2 = ResolvedRateController(self.psm2) if two else None
        self.q2: np.ndarray | None = (
            np.array(self.config.robot2.home, dtype=np.float64) if two else None
        )
        """The second arm's joints (`arms` 2), else None."""
        self.grasped2: list[int] = []
        """Mesh indices of the vertices the second arm holds."""
        self.grasp_point2: np.ndarray | None = None
        self._blocked = False
        self.scene: BuiltScene | None = None
        self.data: mujoco.MjData | None = None
        self.camera: DepthCamera | None = None
        self.camera2: DepthCamera | None = None
        """The second camera (`scene.cameras` 2), fused into every observation."""
        self.q = np.array(self.config.robot.home, dtype=np.float64)
        self.grasped: list[int] = []
        self.grasp_point: np.ndarray | None = None
        self.seed = 0
        self.viewpoint: Viewpoint | None = None
        """The camera drawn from the envelope at the last reset (None with a fixed camera)."""
        self.viewpoint_redraws: list[str] = []
        """Why each degenerate draw of the last reset was rejected (one entry per redraw)."""
        self.timing = {"controller_s": 0.0, "physics_s": 0.0}
        """Accumulated wall time of the controller and of physics steps (for benchmarks)."""
        self._placed_q: np.ndarray | None = None
        """Joints the mocap tool was last placed for (a step that leaves q unchanged skips it)."""
        self._plan: list[np.ndarray] = []
        """Joint positions of the remaining physics steps of the current control period."""
        self._plan_target: np.ndarray | None = None
        self._placed_q2: np.ndarray | None = None
        """The second arm's `_placed_q`, `_plan` and `_plan_target`."""
        self._plan2: list[np.ndarray] = []
        self._plan_target2: np.ndarray | None = None
        self._rot_buf = np.empty(9)
        self._quat_buf = np.empty(4)

    def _check_pose_options(self) -> None:
        """One clear line for a bad pose-mode option (the rest are checked where parsed)."""
        cfg = self.config
        if not isinstance(cfg.full_tool_pose, bool):
            raise ValueError(f"--world.full-tool-pose: True or False, got {cfg.full_tool_pose!r}")
        errors = [
            e
            for e in option_errors(cfg, "world.")
            if e.startswith("--world.move-angle-tolerance-deg:")
        ]
        errors += pose_option_errors(cfg.robot, "world.robot.")
        if errors:
            raise ValueError(errors[0])

    def _check_arm_options(self) -> None:
        """One clear line for a bad two-arm option."""
        cfg = self.config
        if isinstance(cfg.arms, bool) or cfg.arms not in (1, 2):
            raise ValueError(f"--world.arms: 1 or 2, got {cfg.arms!r}")
        names = ("--world.arm-clearance:", "--world.jaw-radius:")
        errors = [e for e in option_errors(cfg, "world.") if e.startswith(names)]
        if cfg.arms == 2:
            errors += [e for e in option_errors(cfg.robot2, "world.robot2.")]
        if errors:
            raise ValueError(errors[0])
        if cfg.arms == 2 and np.allclose(cfg.robot.rcm_position, cfg.robot2.rcm_position):
            raise ValueError(
                "--world.robot2.rcm-position: the two arms share one remote centre of motion "
                f"{tuple(cfg.robot.rcm_position)}; place the second elsewhere"
            )

    # -- lifecycle ------------------------------------------------------------------------------
    def reset(self, params: ObjectSpec, seed: int = 0) -> Observation:
        """Build the scene for `params`, park the tool, and let the object settle under gravity.

        With camera jitter configured, the camera pose is perturbed from `seed` (per episode);
        with a camera envelope, the camera is drawn from it (`draw_viewpoint`).
        """
        if not isinstance(params, ObjectSpec):
            raise TypeError(f"params: expected ObjectSpec, got {type(params).__name__}")
        params.validate()
        self.close()
        self.seed = int(seed)
        self.scene = self._build_scene(params)
        self.data = mujoco.MjData(self.scene.model)
        self.viewpoint, self.viewpoint_redraws = None, []
        if self.config.viewpoints == "fixed":
            self._jitter_camera()
            self.camera = DepthCamera(self.scene, self.config.scene.camera, seed=self.seed)
            if self.scene.second_camera_id is not None:
                self.camera2 = DepthCamera(
                    self.scene,
                    self.config.scene.camera2,
                    seed=self.seed + 1,
                    camera_id=self.scene.second_camera_id,
                )
        self.grasped = []
        self.grasp_point = None
        self.q = np.array(self.config.robot.home, dtype=np.float64)
        self._park_tool()
        self._place_tool()
        if self.config.arms == 2:
            self.grasped2, self.grasp_point2 = [], None
            self._park_tool(1)
            self._place_tool(1)
        mujoco.mj_forward(self.scene.model, self.data)
        if self.config.viewpoints != "fixed":
            self.draw_viewpoint(self.config.envelope)
        self.settle(self.config.settle_time)
        return self.observe()

    def _jitter_camera(self) -> None:
        """Per-episode camera pose noise (`CameraConfig.jitter_mm` / `jitter_deg`), seeded."""
        cam = self.config.scene.camera
        if not cam.jitter_mm and not cam.jitter_deg:
            return
        m, cid = self.scene.model, self.scene.camera_id
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(0xCA3,)))
        m.cam_pos[cid] += rng.uniform(-1.0, 1.0, 3) * (cam.jitter_mm or 0.0) / 1000.0
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.deg2rad(rng.uniform(-1.0, 1.0) * (cam.jitter_deg or 0.0))
        dq = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
        q = np.empty(4)
        mujoco.mju_mulQuat(q, dq, m.cam_quat[cid].copy())  # rotate about a world axis
        m.cam_quat[cid] = q

    def draw_viewpoint(self, envelope: CameraEnvelope) -> Viewpoint:
        """Put the camera at a pose drawn from `envelope` (seeded by `viewpoint_seed`, else the
        reset seed), drawing
        again while the view is degenerate; every rejected draw is recorded in
        `viewpoint_redraws`. Raises after `envelope.max_draws` degenerate draws."""
        envelope.validate()
        m, d = self._require()
        cid = self.scene.camera_id
        v = self.scene.mesh.vertices
        lo, hi = v.min(axis=0), v.max(axis=0)
        centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] / 3])
        length = float(hi[1] - lo[1])
        base = self.config.scene.camera
        self.viewpoint_redraws = []
        seed = self.seed if self.config.viewpoint_seed is None else self.config.viewpoint_seed
        for k in range(envelope.max_draws):
            rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0xE7E, k)))
            vp = sample_viewpoint(
                envelope, centre, rng, beyond=self.config.viewpoints == "beyond-envelope"
            )
            xy = look_at_xyaxes(np.array(vp.position), np.array(vp.target), None, vp.roll_deg)
            rot = np.stack([xy[:3], xy[3:], np.cross(xy[:3], xy[3:])], axis=1)
            quat = np.empty(4)
            mujoco.mju_mat2Quat(quat, rot.ravel())
            m.cam_pos[cid], m.cam_quat[cid], m.cam_fovy[cid] = vp.position, quat, vp.fovy
            m.cam_sensorsize[cid] = 0.0  # field-of-view mode, whatever the configured camera
            cam = replace(
                base,
                position=vp.position,
                target=vp.target,
                roll_deg=vp.roll_deg,
                fovy=vp.fovy,
                width=vp.width,
                height=vp.height,
                **dict.fromkeys(("fx", "fy", "cx", "cy", "preset", "quaternion", "matrix"), None),
                **dict.fromkeys(("pose_file", "up", "jitter_mm", "jitter_deg"), None),
            )
            if self.camera is not None:
                self.camera.close()
            self.camera = DepthCamera(self.scene, cam, seed=self.seed)
            mujoco.mj_forward(m, d)
            frame = self.camera.capture(d)
            why = degenerate_reason(envelope, int(frame.mask.sum()), frame.cloud, length)
            if why is None:
                self.viewpoint = vp
                return vp
            self.viewpoint_redraws.append(why)
        raise RuntimeError(
            f"camera_envelope: {envelope.max_draws} draws in a row saw the object badly "
            f"(last: {self.viewpoint_redraws[-1]}); widen the envelope or check the object"
        )

    def _build_scene(self, params: ObjectSpec) -> BuiltScene:
        """The configured scene builder's scene; with two arms, built with two tools."""
        build = resolve_scene_builder(self.config.scene_builder)
        if self.config.arms == 1:
            return build(params, self.config.scene)
        if "tools" not in inspect.signature(build).parameters:
            raise ValueError(
                f"--world.arms 2: the scene builder {self.config.scene_builder!r} builds one "
                "tool (it takes no `tools` argument); use the default scene"
            )
        return build(params, self.config.scene, tools=2)

    def _park_tool(self, arm: int = 0) -> None:
        """Start the tool high above the free end, out of the object (the second arm: straight
        below its RCM at the same height)."""
        top = self.scene.mesh.vertices[:, 2].max()
        free_end = self.scene.mesh.vertices[:, 1].max()
        if arm == 0:
            self.q = self.controller.inverse_kinematics(np.array([0.0, free_end * 0.5, top + 0.08]))
            return
        rcm = self.psm2.rcm_position()
        self.q2 = self.controller2.inverse_kinematics(np.array([rcm[0], rcm[1], top + 0.08]))
        gap = self.instrument_gap()
        if gap < self.config.arm_clearance:
            raise ValueError(
                f"--world.robot2.rcm-position: the parked instruments are {gap * 1000:.1f} mm "
                f"apart, closer than --world.arm-clearance {self.config.arm_clearance * 1000:g} "
                "mm; place the second arm farther from the first"
            )

    def close(self) -> None:
        for cam in (self.camera, self.camera2):
            if cam is not None:
                cam.close()
        self.camera = self.camera2 = None

    def __del__(self) -> None:  # renderer contexts are a finite resource
        try:
            self.close()
        except Exception:
            pass

    def _require(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        if self.scene is None or self.data is None:
            raise RuntimeError("SimWorld: call reset(params) before using the world")
        return self.scene.model, self.data

    # -- state ----------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self._require()[1].time)

    def tool_position(self, arm: int = 0) -> np.ndarray:
        if arm == 0:
            return self.psm.tip_position(self.q)
        self._check_arm(arm)
        return self.psm2.tip_position(self.q2)

    def tool_rotation(self, arm: int = 0) -> np.ndarray:
        """World rotation of the tool body as placed (3x3): the PSM's tool frame with
        `full_tool_pose`, else the legacy frame along the RCM-to-tip line."""
        _, d = self._require()
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, d.mocap_quat[self._mocap(arm)])
        return rot.reshape(3, 3)

    # -- arms -----------------------------------------------------------------------------------
    def _check_arm(self, arm: int) -> None:
        if isinstance(arm, bool) or arm not in (0, 1):
            raise ValueError(f"arm: 0 or 1, got {arm!r}")
        if arm == 1 and self.config.arms != 2:
            raise ValueError("arm 1: this world has one arm; set WorldConfig.arms 2 (--world.arms)")

    def _psm(self, arm: int) -> PSM:
        self._check_arm(arm)
        return self.psm if arm == 0 else self.psm2

    def _controller(self, arm: int) -> ResolvedRateController:
        return self.controller if arm == 0 else self.controller2

    def joints(self, arm: int = 0) -> np.ndarray:
        """The arm's joint vector (a copy): `q` for arm 0, `q2` for arm 1."""
        self._check_arm(arm)
        return (self.q if arm == 0 else self.q2).copy()

    def _set_joints(self, arm: int, q: np.ndarray) -> None:
        if arm == 0:
            self.q = q
        else:
            self.q2 = q

    def _mocap(self, arm: int) -> int:
        self._check_arm(arm)
        return self.scene.tool_mocap if arm == 0 else self.scene.tool_mocap2

    def _grasp_eq(self, arm: int) -> dict[int, int]:
        self._check_arm(arm)
        return self.scene.grasp_eq if arm == 0 else self.scene.grasp_eq2

    def held_vertices(self, arm: int = 0) -> list[int]:
        """Mesh indices of the vertices the arm holds (`grasped` for arm 0, `grasped2`)."""
        self._check_arm(arm)
        return list(self.grasped if arm == 0 else self.grasped2)

    def instrument_segments(
        self, q: np.ndarray | None = None, q2: np.ndarray | None = None
    ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """((RCM, tip) of arm 0, (RCM, tip) of arm 1) for these joints (default: the current)."""
        self._check_arm(1)
        q = self.q if q is None else q
        q2 = self.q2 if q2 is None else q2
        return (
            (self.psm.rcm_position(), self.psm.tip_position(q)),
            (self.psm2.rcm_position(), self.psm2.tip_position(q2)),
        )

    def instrument_gap(self, q: np.ndarray | None = None, q2: np.ndarray | None = None) -> float:
        """Gap (m) between the two instruments (`sim.arms.instrument_gap`) for these joints
        (default: the current); the two-arm moves keep it at least `arm_clearance`."""
        (r0, t0), (r1, t1) = self.instrument_segments(q, q2)
        return instrument_gap((r0, r1), (t0, t1), self.config.jaw_radius)

    def tool_workspace(self, height: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) corners of the box two-arm targets are drawn in: the object's free part
        in x and y (as `graspable_vertices` counts it), from its top to `height` above it, all
        taken from the mesh at rest (so the box does not follow the object as it deforms)."""
        self._require()
        v = self.scene.mesh.vertices
        lo, hi = v.min(axis=0), v.max(axis=0)
        fixed = np.asarray(self.scene.mesh.fixed, dtype=np.int64)
        at_max = len(fixed) > 0 and v[fixed, 1].mean() > 0.5 * (lo[1] + hi[1])
        margin = 0.25 * (hi[1] - lo[1])
        y0, y1 = (lo[1], hi[1] - margin) if at_max else (lo[1] + margin, hi[1])
        return np.array([lo[0], y0, hi[2]]), np.array([hi[0], y1, hi[2] + height])

    def sample_tool_targets(
        self,
        rng: np.random.Generator,
        n: int = 1,
        low: np.ndarray | None = None,
        high: np.ndarray | None = None,
    ) -> np.ndarray:
        """`n` pairs of tip targets (n x 2 x 3) over the workspace (default `tool_workspace()`)
        that both arms reach and that keep the instruments `arm_clearance` apart at the targets
        and along straight moves there from where the tips are now (`sim.arms`)."""
        self._require()
        self._check_arm(1)
        if low is None or high is None:
            wl, wh = self.tool_workspace()
            low = wl if low is None else low
            high = wh if high is None else high
        return sample_target_pairs(
            (self.controller, self.controller2),
            rng,
            int(n),
            low,
            high,
            self.config.arm_clearance,
            self.config.jaw_radius,
            starts=(self.tool_position(0), self.tool_position(1)),
            joints=(self.q, self.q2),
        )

    def surface_positions(self) -> np.ndarray:
        m, d = self._require()
        adr = m.flex_vertadr[self.scene.flex_id]
        n = m.flex_vertnum[self.scene.flex_id]
        return d.flexvert_xpos[adr : adr + n][self.scene.surface].copy()

    def vertex_positions(self) -> np.ndarray:
        m, d = self._require()
        adr = m.flex_vertadr[self.scene.flex_id]
        n = m.flex_vertnum[self.scene.flex_id]
        return d.flexvert_xpos[adr : adr + n].copy()

    def get_state(self) -> dict:
        """Everything needed to restore this moment exactly (physics, robot, grasp)."""
        m, d = self._require()
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, state, spec)
        eq = list(self.scene.grasp_eq.values())
        out = {
            "physics": state,
            "q": self.q.copy(),
            "grasped": list(self.grasped),
            "grasp_point": None if self.grasp_point is None else self.grasp_point.copy(),
            "eq_data": m.eq_data[eq].copy(),
        }
        if self.config.arms == 2:  # the second arm's own keys; a one-arm state has none
            out["q2"] = self.q2.copy()
            out["grasped2"] = list(self.grasped2)
            out["grasp_point2"] = None if self.grasp_point2 is None else self.grasp_point2.copy()
            out["eq_data2"] = m.eq_data[list(self.scene.grasp_eq2.values())].copy()
        return out

    def set_state(self, state: dict) -> None:
        m, d = self._require()
        if ("q2" in state) != (self.config.arms == 2):
            raise ValueError(
                f"set_state: a {'two' if 'q2' in state else 'one'}-arm state cannot restore a "
                f"world with {self.config.arms} arm(s) (WorldConfig.arms)"
            )
        mujoco.mj_setState(m, d, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
        self.q = np.array(state["q"], dtype=np.float64)
        self.grasped = list(state["grasped"])
        self.grasp_point = None if state["grasp_point"] is None else state["grasp_point"].copy()
        m.eq_data[list(self.scene.grasp_eq.values())] = state["eq_data"]
        self._place_tool()
        if self.config.arms == 2:
            self.q2 = np.array(state["q2"], dtype=np.float64)
            self.grasped2 = list(state["grasped2"])
            p2 = state["grasp_point2"]
            self.grasp_point2 = None if p2 is None else np.array(p2, dtype=np.float64)
            m.eq_data[list(self.scene.grasp_eq2.values())] = state["eq_data2"]
            self._place_tool(1)
        mujoco.mj_forward(m, d)

    # -- robot ----------------------------------------------------------------------------------
    def _place_tool(self, arm: int = 0) -> None:
        """Put the arm's mocap tool at its PSM tip, its z-axis along the shaft (away from the
        RCM); clears the arm's control-period plan."""
        m, d = self._require()
        if arm == 0:
            self._placed_q = self.q.copy()
            self._plan = []
        else:
            self._placed_q2 = self.q2.copy()
            self._plan2 = []
        if self.config.full_tool_pose:
            self._place_tool_full_pose(d, arm)
        else:
            self._place_tool_closed_form(d, arm)

    def _place_tool_full_pose(self, d: mujoco.MjData, arm: int = 0) -> None:
        """The mocap tool at the tip with the PSM's full tool rotation (wrist included)."""
        psm, q = (self.psm, self.q) if arm == 0 else (self.psm2, self.q2)
        position, rotation = psm.tool_pose(q)
        mid = self._mocap(arm)
        d.mocap_pos[mid] = position
        mujoco.mju_mat2Quat(self._quat_buf, rotation.ravel())
        d.mocap_quat[mid] = self._quat_buf

    def _place_tool_closed_form(self, d: mujoco.MjData, arm: int = 0) -> None:
        """`_place_tool`'s pose from the closed-form tip, in scalar maths (runs every step)."""
        psm, q = (self.psm, self.q) if arm == 0 else (self.psm2, self.q2)
        tx, ty, tz = psm.base_to_world(psm.tip_and_jacobian_base(q)[0])
        mid = self.scene.tool_mocap if arm == 0 else self.scene.tool_mocap2
        d.mocap_pos[mid] = (tx, ty, tz)
        ox, oy, oz = psm._origin
        ax, ay, az = tx - ox, ty - oy, tz - oz
        n = math.sqrt(ax * ax + ay * ay + az * az) + 1e-12
        zx, zy, zz = -ax / n, -ay / n, -az / n
        # x = (0, 1, 0) x z, or (1, 0, 0) x z when the shaft is vertical in y.
        xx, xy, xz = zz, 0.0, -zx
        if math.sqrt(xx * xx + xz * xz) < 1e-6:
            xx, xy, xz = 0.0, -zz, zy
        nx = math.sqrt(xx * xx + xy * xy + xz * xz)
        xx, xy, xz = xx / nx, xy / nx, xz / nx
        yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
        rot = self._rot_buf
        rot[:] = (xx, yx, zx, xy, yy, zy, xz, yz, zz)
        mujoco.mju_mat2Quat(self._quat_buf, rot)
        d.mocap_quat[mid] = self._quat_buf

    def grasp(self, point: np.ndarray, arm: int = 0) -> list[int]:
        """Move the tool to `point` and hold every surface vertex within the grasp radius.

        With two arms, `arm` picks the tool; a vertex the other arm holds is refused, and so is a
        placement closer than `arm_clearance` to the other instrument (the tool is placed
        directly, as with one arm: only where it ends up is checked)."""
        m, d = self._require()
        self._check_arm(arm)
        point = check_vector(point, "grasp point")
        surf = self.surface_positions()
        dist = np.linalg.norm(surf - point, axis=1)
        nearest = float(dist.min())
        if nearest > self.config.max_grasp_distance:
            raise ValueError(
                f"grasp point {np.round(point, 4).tolist()}: {nearest * 1000:.1f} mm from the "
                f"object surface (at most {self.config.max_grasp_distance * 1000:.0f} mm allowed)"
            )
        radius = self.config.scene.sim.grasp_radius
        order = np.argsort(dist)
        k = self.config.scene.sim.grasp_min_vertices
        near = order[(dist[order] <= radius) | (np.arange(len(order)) < k)]
        held = [int(i) for i in self.scene.surface[near] if int(i) in self.scene.grasp_eq]
        if not held:
            raise ValueError(
                f"grasp point {np.round(point, 4).tolist()}: only fixed vertices nearby; "
                "grasp the free part of the object"
            )
        if self.config.arms == 2:
            shared = sorted(set(held) & set(self.held_vertices(1 - arm)))
            if shared:
                raise ValueError(
                    f"grasp point {np.round(point, 4).tolist()}: vertices {shared} are already "
                    f"held by arm {1 - arm}; a vertex is held by one arm at a time (grasp "
                    f"farther from it or release arm {1 - arm} first)"
                )
        self.release(arm)
        psm, ctrl = self._psm(arm), self._controller(arm)
        q = ctrl.inverse_kinematics(point, self.q if arm == 0 else self.q2)
        reach_err = np.linalg.norm(psm.tip_position(q) - point)
        if reach_err > 1e-3:
            raise ValueError(
                f"grasp point {np.round(point, 4).tolist()}: outside the PSM workspace "
                f"(closest reachable tip is {reach_err * 1000:.1f} mm away)"
            )
        if self.config.arms == 2:
            gap = self.instrument_gap(q, None) if arm == 0 else self.instrument_gap(None, q)
            if gap < self.config.arm_clearance:
                raise ValueError(
                    f"grasp point {np.round(point, 4).tolist()}: arm {arm}'s instrument would "
                    f"pass {gap * 1000:.1f} mm from arm {1 - arm}'s (clearance "
                    f"{self.config.arm_clearance * 1000:g} mm, --world.arm-clearance)"
                )
        self._set_joints(arm, q)
        if arm == 0:
            self._place_tool()
        else:
            self._place_tool(1)
        mujoco.mj_forward(m, d)
        mocap, grasp_eq = self._mocap(arm), self._grasp_eq(arm)
        tip = d.mocap_pos[mocap].copy()
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, d.mocap_quat[mocap])
        rot = rot.reshape(3, 3)
        verts = self.vertex_positions()
        for i in held:
            e = grasp_eq[i]
            m.eq_data[e, 0:3] = 0.0
            m.eq_data[e, 3:6] = rot.T @ (verts[i] - tip)
            d.eq_active[e] = 1
        if arm == 0:
            self.grasped = held
            self.grasp_point = point.copy()
        else:
            self.grasped2 = held
            self.grasp_point2 = point.copy()
        return held

    def graspable_vertices(
        self, min_normal_z: float = 0.3, fixed_margin: float = 0.25
    ) -> np.ndarray:
        """Mesh indices of the surface vertices a top-down tool can grasp.

        Upward-facing (outward normal z above `min_normal_z`), not pinned, and beyond
        `fixed_margin` of the object's length from the fixed end (the -y end for the primitives;
        the +y end when the pinned vertices lie there, as in custom scenes).
        """
        self._require()
        verts = self.vertex_positions()
        normals = self.scene.mesh.vertex_normals(verts)
        surf = np.asarray(self.scene.surface, dtype=np.int64)
        y0, y1 = verts[:, 1].min(), verts[:, 1].max()
        fixed = np.asarray(self.scene.mesh.fixed, dtype=np.int64)
        fixed_at_max = len(fixed) > 0 and verts[fixed, 1].mean() > 0.5 * (y0 + y1)
        from_fixed = y1 - verts[surf, 1] if fixed_at_max else verts[surf, 1] - y0
        ok = (normals[surf, 2] > min_normal_z) & (from_fixed > fixed_margin * (y1 - y0))
        ok &= np.isin(surf, np.fromiter(self.scene.grasp_eq.keys(), dtype=np.int64))
        return surf[ok]

    def sample_manipulation_point(self, rng: np.random.Generator, arm: int = 0) -> np.ndarray:
        """A random graspable surface point on the free part of the object, reachable by the PSM
        (`arm`'s, with two arms)."""
        psm, ctrl = self._psm(arm), self._controller(arm)
        q0 = self.q if arm == 0 else self.q2
        candidates = self.graspable_vertices()
        if len(candidates) == 0:
            raise RuntimeError("no graspable surface vertex on the free part of the object")
        verts = self.vertex_positions()
        for i in rng.permutation(candidates)[:50]:
            p = verts[i]
            q = ctrl.inverse_kinematics(p, q0)
            if np.linalg.norm(psm.tip_position(q) - p) < 1e-3:
                return p.copy()
        raise RuntimeError("no graspable point of the object is inside the PSM workspace")

    def grasp_anchor_errors(self, arm: int = 0) -> np.ndarray:
        """Distance (m) of each held vertex (`held_vertices(arm)`) from its attachment point:
        its grasp-time offset carried in the tool frame."""
        m, d = self._require()
        held, mocap, grasp_eq = self.held_vertices(arm), self._mocap(arm), self._grasp_eq(arm)
        if not held:
            return np.zeros(0)
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, d.mocap_quat[mocap])
        rot = rot.reshape(3, 3)
        tip = d.mocap_pos[mocap]
        verts = self.vertex_positions()[held]
        anchors = np.array([m.eq_data[grasp_eq[i], 3:6] for i in held])
        return np.linalg.norm(verts - (tip + anchors @ rot.T), axis=1)

    def grasp_error(self, arm: int = 0) -> float:
        """Largest distance (m) between a held vertex and its attachment point on the tool."""
        errors = self.grasp_anchor_errors(arm)
        return float(errors.max()) if len(errors) else 0.0

    def release(self, arm: int = 0) -> None:
        m, d = self._require()
        grasp_eq = self._grasp_eq(arm)
        for i in self.grasped if arm == 0 else self.grasped2:
            d.eq_active[grasp_eq[i]] = 0
        if arm == 0:
            self.grasped = []
            self.grasp_point = None
        else:
            self.grasped2 = []
            self.grasp_point2 = None

    # -- stepping -------------------------------------------------------------------------------
    def step(self, target: np.ndarray | None = None, rotation: np.ndarray | None = None) -> None:
        """One physics step; with a target, the controller first moves the joints one period
        (with a `rotation` too, the pose controller: tip position and tool rotation). With two
        arms, the first arm's step (`step_arms`: the second holds still)."""
        if self.config.arms == 2:
            self.step_arms([target, None], [rotation, None])
            return
        m, d = self._require()
        t0 = time.perf_counter()
        if target is not None:
            self.q = self._next_joints(0, target, rotation, m.opt.timestep)
            if self._placed_q is None or self.q.tolist() != self._placed_q.tolist():
                plan = self._plan
                self._place_tool()  # (clears the plan: restore it)
                self._plan = plan
        t1 = time.perf_counter()
        mujoco.mj_step(m, d)
        self._check_divergence()
        self.timing["controller_s"] += t1 - t0
        self.timing["physics_s"] += time.perf_counter() - t1

    def _next_joints(
        self, arm: int, target: np.ndarray, rotation: np.ndarray | None, dt: float
    ) -> np.ndarray:
        """The arm's joints after one physics step of its controller toward the target."""
        q = self.q if arm == 0 else self.q2
        ctrl = self.controller if arm == 0 else self.controller2
        if self.config.control_period is not None:
            return self._planned_step(target, dt, rotation, arm)
        if rotation is not None:
            return ctrl.pose_step(q, target, rotation, dt)
        return ctrl.step(q, target, dt)

    def step_arms(
        self,
        targets: Sequence[np.ndarray | None],
        rotations: Sequence[np.ndarray | None] | None = None,
    ) -> None:
        """One physics step of a two-arm world: each arm with a target (and a rotation, for
        pose control) moves one controller period, an arm with None holds still. A step that
        would bring the instruments closer than `arm_clearance` (and closer than they are) is
        not taken: both arms hold and the current move stops (`MoveResult.blocked`)."""
        m, d = self._require()
        self._check_arm(1)
        rotations = [None, None] if rotations is None else rotations
        t0 = time.perf_counter()
        old = (self.q, self.q2)
        new = [
            old[a]
            if targets[a] is None
            else self._next_joints(a, targets[a], rotations[a], m.opt.timestep)
            for a in (0, 1)
        ]
        if any(new[a] is not old[a] for a in (0, 1)):
            gap = self.instrument_gap(new[0], new[1])
            if gap < self.config.arm_clearance and gap < self.instrument_gap(*old):
                new = list(old)
                self._plan, self._plan2 = [], []
                self._blocked = True
            self.q, self.q2 = new
            if self._placed_q is None or self.q.tolist() != self._placed_q.tolist():
                plan = self._plan
                self._place_tool()  # (clears the plan: restore it)
                self._plan = plan
            if self._placed_q2 is None or self.q2.tolist() != self._placed_q2.tolist():
                plan = self._plan2
                self._place_tool(1)
                self._plan2 = plan
        t1 = time.perf_counter()
        mujoco.mj_step(m, d)
        self._check_divergence()
        self.timing["controller_s"] += t1 - t0
        self.timing["physics_s"] += time.perf_counter() - t1

    def _planned_step(
        self, target: np.ndarray, dt: float, rotation: np.ndarray | None = None, arm: int = 0
    ) -> np.ndarray:
        """Joints for the next physics step at the control rate: one controller update per
        `control_period`, whose joint velocity is held (clipped to the limits) until the next."""
        q = self.q if arm == 0 else self.q2
        psm, ctrl = (self.psm, self.controller) if arm == 0 else (self.psm2, self.controller2)
        target = np.asarray(target, dtype=np.float64)
        key = target if rotation is None else np.concatenate([target, np.ravel(rotation)])
        plan_name, target_name = ("_plan2", "_plan_target2") if arm else ("_plan", "_plan_target")
        planned = getattr(self, target_name)
        if not getattr(self, plan_name) or planned is None or not np.array_equal(key, planned):
            n = max(1, int(round(float(self.config.control_period) / dt)))
            if rotation is None:
                qdot = ctrl.joint_velocity(q, target)
            else:
                qdot = ctrl.pose_joint_velocity(q, target, rotation)
            if not qdot.any():
                setattr(self, plan_name, [])
                return q
            steps = np.arange(1, n + 1, dtype=np.float64)[:, None] * dt
            plan = np.clip(q + steps * qdot, psm.lower, psm.upper)
            setattr(self, plan_name, list(plan[::-1]))
            setattr(self, target_name, key.copy())
        return getattr(self, plan_name).pop()

    def _check_divergence(self) -> None:
        m, d = self.scene.model, self.data
        # MuJoCo resets the state itself on NaN and counts a warning; both count as divergence.
        bad_counts = [int(d.warning[w].number) for w in _BAD_STATE_WARNINGS]
        if sum(bad_counts) > 0:
            raise SimulationDiverged(
                f"NaN or huge value in the simulation state at t={d.time:.3f} s "
                f"(MuJoCo reset it; bad qpos/qvel/qacc counts {bad_counts}); object "
                f"{self.scene.params.shape} E={self.scene.params.young:.0f} Pa"
            )
        if not np.isfinite(d.qpos).all() or not np.isfinite(d.qvel).all():
            bad = int(np.flatnonzero(~np.isfinite(d.qpos) | ~np.isfinite(d.qvel))[0])
            raise SimulationDiverged(
                f"NaN in the simulation at t={d.time:.3f} s (dof {bad}); object "
                f"{self.scene.params.shape} E={self.scene.params.young:.0f} Pa"
            )
        vmax = float(np.abs(d.qvel).max()) if m.nv else 0.0
        if vmax > self.config.max_vertex_speed:
            raise SimulationDiverged(
                f"exploding velocity {vmax:.1f} m/s (limit {self.config.max_vertex_speed}) at "
                f"t={d.time:.3f} s; object {self.scene.params.shape} "
                f"E={self.scene.params.young:.0f} Pa"
            )

    def settle(self, max_time: float | None = None) -> float:
        """Step with the tool still until the object is at rest; returns the time taken."""
        m, d = self._require()
        max_time = self.config.settle_time if max_time is None else max_time
        t0 = d.time
        target = self.tool_position() if self.grasped else None
        while d.time - t0 < max_time:
            for _ in range(10):
                self.step(target)
            if np.abs(d.qvel).max() < self.config.settle_speed:
                break
        return float(d.time - t0)

    def move_tool(
        self,
        delta: np.ndarray,
        time_limit: float | None = None,
        record_every: float | None = None,
        hold: bool = True,
        tolerance: float | None = None,
        *,
        arm: int = 0,
    ) -> MoveResult:
        """Drive the tool by `delta` (m) through the controller until within tolerance or timeout.

        With `record_every` (s), a checkpoint (observation and robot state) is taken at that
        period of motion, the first at the start; the data layer builds its trajectories from it.
        `tolerance` (m, per axis): None is the config's `move_tolerance`. `arm`: which tool, with
        two arms (the other holds still).
        """
        m, d = self._require()
        delta = check_vector(delta, "tool displacement")
        if np.linalg.norm(delta) > 1.0:
            raise ValueError(f"tool displacement: {np.linalg.norm(delta):.3f} m is beyond reach")
        target = self.tool_position(arm) + delta
        return self.move_tool_to(target, time_limit, record_every, hold, tolerance, arm=arm)

    def move_tool_to(
        self,
        target: np.ndarray,
        time_limit: float | None = None,
        record_every: float | None = None,
        hold: bool = True,
        tolerance: float | None = None,
        rotation: np.ndarray | None = None,
        angle_tolerance_deg: float | None = None,
        *,
        arm: int = 0,
    ) -> MoveResult:
        """Drive the tool tip to `target` (m) until every axis is within `tolerance` (None:
        `move_tolerance`) or the time limit; then hold the tip there for `hold_time`.

        With `rotation` (3x3, world; needs `full_tool_pose`) the pose controller drives all six
        joints and the move also waits for the tool frame to come within `angle_tolerance_deg`
        (None: `move_angle_tolerance_deg`, else 1 degree); the hold keeps the rotation too.
        The result's `error` is the position error; `angle_error_deg(rotation)` gives the
        rotation's. With two arms, `arm` picks the tool and the other holds still
        (`move_tools_to` with one target).
        """
        m, d = self._require()
        self._check_arm(arm)
        if self.config.arms == 2:
            targets: list[np.ndarray | None] = [None, None]
            rotations: list[np.ndarray | None] = [None, None]
            targets[arm], rotations[arm] = target, rotation
            res = self.move_tools_to(
                targets, rotations, time_limit, record_every, hold, tolerance, angle_tolerance_deg
            )
            return MoveResult(
                res.reached[arm], res.time, res.errors[arm], res.checkpoints, res.blocked
            )
        target = check_vector(target, "tool target")
        limit = self.config.move_time_limit if time_limit is None else float(time_limit)
        t0 = d.time
        checkpoints: list[dict] = []
        next_record = t0
        tol = self.config.move_tolerance if tolerance is None else float(tolerance)
        if rotation is not None:
            rotation, ang_tol = self._pose_target(rotation, tol, angle_tolerance_deg)
        reached = False
        while True:
            if record_every is not None and d.time >= next_record - 1e-9:
                checkpoints.append(self.checkpoint())
                next_record += record_every
            if rotation is None:
                reached = bool(np.all(np.abs(target - self.tool_position()) <= tol))
            else:
                dp, dw = self.controller.pose_error(self.q, target, rotation)
                reached = bool(np.all(np.abs(dp) <= tol) and np.linalg.norm(dw) <= ang_tol)
            if reached or d.time - t0 >= limit:
                break
            self.step(target, rotation)
        if hold and self.config.hold_time > 0:
            hold_target = self.tool_position()
            hold_rotation = None if rotation is None else self.psm.tool_rotation(self.q)
            t1 = d.time
            still = self.config.settle_speed
            n = 0
            while d.time - t1 < self.config.hold_time:
                self.step(hold_target, hold_rotation)
                n += 1
                if self.config.hold_until_still and n % 10 == 0 and np.abs(d.qvel).max() < still:
                    break
        return MoveResult(reached, float(d.time - t0), target - self.tool_position(), checkpoints)

    def _pose_target(
        self, rotation: np.ndarray, tol: float, angle_tolerance_deg: float | None
    ) -> tuple[np.ndarray, float]:
        """(the checked target rotation, the angle tolerance in radians) of a pose move."""
        if not self.config.full_tool_pose:
            raise RuntimeError(
                "move_tool_pose: the tool body follows only the shaft direction; set "
                "WorldConfig.full_tool_pose (--world.full-tool-pose) before reset"
            )
        rotation = check_rotation(rotation, "tool target rotation")
        if angle_tolerance_deg is None:
            angle_tolerance_deg = self.config.move_angle_tolerance_deg
        ang_tol = math.radians(1.0 if angle_tolerance_deg is None else float(angle_tolerance_deg))
        if not (math.isfinite(tol) and tol > 0 and math.isfinite(ang_tol) and ang_tol > 0):
            raise ValueError(
                f"move_tool_pose: tolerances must be positive, got {tol!r} m and "
                f"{angle_tolerance_deg!r} deg"
            )
        return rotation, ang_tol

    def move_tool_pose(
        self,
        position: np.ndarray,
        rotation: np.ndarray,
        time_limit: float | None = None,
        record_every: float | None = None,
        hold: bool = True,
        tolerance: float | None = None,
        angle_tolerance_deg: float | None = None,
        *,
        arm: int = 0,
    ) -> MoveResult:
        """Drive the tool tip to `position` (m) and the tool frame to `rotation` (3x3, world)
        with the pose controller (all six joints): `move_tool_to` with a rotation."""
        return self.move_tool_to(
            position,
            time_limit,
            record_every,
            hold,
            tolerance,
            rotation,
            angle_tolerance_deg,
            arm=arm,
        )

    def angle_error_deg(self, rotation: np.ndarray, arm: int = 0) -> float:
        """Angle (degrees) between the PSM's tool frame (`arm`'s) and `rotation`."""
        rotation = check_rotation(rotation)
        psm, q = (self.psm, self.q) if arm == 0 else (self._psm(arm), self.q2)
        rot = rotation @ psm.tool_rotation(q).T
        return math.degrees(float(np.linalg.norm(rotation_vector(rot))))

    def move_tools_to(
        self,
        targets: Sequence[np.ndarray | None],
        rotations: Sequence[np.ndarray | None] | None = None,
        time_limit: float | None = None,
        record_every: float | None = None,
        hold: bool = True,
        tolerance: float | None = None,
        angle_tolerance_deg: float | None = None,
    ) -> ArmsMoveResult:
        """Drive both tools together, in one physics loop, to `targets` ([arm 0's, arm 1's]; None
        holds that arm still) until every moving arm is within `tolerance` on every axis (and,
        with its rotation, within `angle_tolerance_deg`) or at the time limit; then hold both
        for `hold_time`. Options as in `move_tool_to`.

        Clearance: targets that would leave the instruments closer than `arm_clearance` are
        refused (ValueError); a move whose path would is stopped where it gets there
        (`blocked`). `min_gap` is the smallest gap over every step of the move and hold.
        """
        m, d = self._require()
        self._check_arm(1)
        if len(targets) != 2 or (rotations is not None and len(rotations) != 2):
            raise ValueError("move_tools_to: give two targets (and rotations), one per arm")
        tol = self.config.move_tolerance if tolerance is None else float(tolerance)
        goal = [
            None if t is None else check_vector(t, f"arm {a} target") for a, t in enumerate(targets)
        ]
        rots: list[np.ndarray | None] = [None, None]
        ang_tol = 0.0
        for a, r in enumerate(rotations or (None, None)):
            if r is None:
                continue
            if goal[a] is None:
                raise ValueError(f"move_tools_to: arm {a} has a rotation but no target")
            rots[a], ang_tol = self._pose_target(r, tol, angle_tolerance_deg)
        ends = [self.tool_position(a) if goal[a] is None else goal[a] for a in (0, 1)]
        (r0, _), (r1, _) = self.instrument_segments()
        end_gap = instrument_gap((r0, r1), ends, self.config.jaw_radius)
        if end_gap < self.config.arm_clearance:
            raise ValueError(
                f"move_tools_to: at these targets the instruments would be {end_gap * 1000:.1f} "
                f"mm apart, closer than --world.arm-clearance "
                f"{self.config.arm_clearance * 1000:g} mm; choose targets farther apart"
            )
        limit = self.config.move_time_limit if time_limit is None else float(time_limit)
        t0 = d.time
        checkpoints: list[dict] = []
        next_record = t0
        self._blocked = False
        min_gap = self.instrument_gap()

        def arrived(a: int) -> bool:
            if goal[a] is None:
                return True
            if rots[a] is None:
                return bool(np.all(np.abs(goal[a] - self.tool_position(a)) <= tol))
            dp, dw = self._controller(a).pose_error(self.joints(a), goal[a], rots[a])
            return bool(np.all(np.abs(dp) <= tol) and np.linalg.norm(dw) <= ang_tol)

        while True:
            if record_every is not None and d.time >= next_record - 1e-9:
                checkpoints.append(self.checkpoint())
                next_record += record_every
            reached = (arrived(0), arrived(1))
            if all(reached) or self._blocked or d.time - t0 >= limit:
                break
            self.step_arms(goal, rots)
            min_gap = min(min_gap, self.instrument_gap())
        blocked = self._blocked
        if hold and self.config.hold_time > 0:
            held = [None if goal[a] is None else self.tool_position(a) for a in (0, 1)]
            held_rot = [
                None if rots[a] is None else self._psm(a).tool_rotation(self.joints(a))
                for a in (0, 1)
            ]
            t1 = d.time
            still = self.config.settle_speed
            n = 0
            while d.time - t1 < self.config.hold_time:
                self.step_arms(held, held_rot)
                min_gap = min(min_gap, self.instrument_gap())
                n += 1
                if self.config.hold_until_still and n % 10 == 0 and np.abs(d.qvel).max() < still:
                    break
        errors = np.array(
            [np.zeros(3) if goal[a] is None else goal[a] - self.tool_position(a) for a in (0, 1)]
        )
        return ArmsMoveResult(reached, float(d.time - t0), errors, checkpoints, blocked, min_gap)

    # -- sensing --------------------------------------------------------------------------------
    def checkpoint(self) -> dict:
        obs = self.observe()
        out = {
            "cloud": obs.cloud,
            "organized": obs.organized,
            "tool_position": obs.tool_position,
            "joint_positions": obs.joint_positions,
            "time": self.time,
            "surface_vertices": obs.surface_vertices,
        }
        if self.config.arms == 2:  # the second tool too; one-arm checkpoints keep their keys
            out["tool_position2"] = self.tool_position(1)
            out["joint_positions2"] = self.q2.copy()
        return out

    def observe(self) -> Observation:
        """Render the camera view and extract the object's partial-view cloud."""
        m, d = self._require()
        self.update_positions()
        frame = self.camera.capture(d)
        raw = frame.cloud
        if self.camera2 is not None:  # two calibrated views: one cloud before sampling
            raw = fuse_clouds([raw, self.camera2.capture(d).cloud])
        if raw.shape[0] < 16:
            raise RuntimeError(
                f"camera sees only {raw.shape[0]} object points; check the camera pose"
            )
        return Observation(
            organized=frame.points.astype(np.float32),
            mask=frame.mask,
            tool_position=self.tool_position(),
            joint_positions=self.q.copy(),
            surface_vertices=self.surface_positions(),
            raw_cloud=raw.astype(np.float32),
            cloud_points=self.config.cloud_points,
            _raw=raw,
        )

    def project_to_image(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates of world points in the camera image (for overlays)."""
        self.update_positions()
        return self.camera.project(self.data, points)

    def update_positions(self) -> None:
        """Body, mocap and flex-vertex positions for the current state (mj_step leaves them one
        step stale); far cheaper than a full mj_forward. Call before reading `data` directly."""
        m, d = self._require()
        mujoco.mj_kinematics(m, d)
        mujoco.mj_flex(m, d)

    def render_rgb(self) -> np.ndarray:
        m, d = self._require()
        self.update_positions()
        return self.camera.render_rgb(d)

    def clone_config(self) -> WorldConfig:
        return copy.deepcopy(self.config)
