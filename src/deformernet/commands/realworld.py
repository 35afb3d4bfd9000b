"""`deformernet servo` and `deformernet predict`: the trained policy on real (or simulated) data.

    # closed loop against the simulator (default), goal made as in the env and saved
    deformernet servo --checkpoint RUN --out servo_out
    # the same loop on your arm: a class implementing the Robot (and Camera) protocols
    deformernet servo --robot my_arm.py:MyArm --goal goal.ply --checkpoint RUN --segment
    # one action for a loop that lives elsewhere (ROS node, MATLAB, ...), JSON on stdout
    deformernet predict --current c.ply --goal g.ply --checkpoint RUN

Inputs are any cloud `geometry.io.read_cloud` reads (PLY, PCD, NPZ, ROS 1/2 bags, depth PNG with
`--intrinsics`); `--segment` runs `perception.segment_object` on raw scene clouds first.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np

from deformernet.config import (
    OUT_DIR,
    POSITIVE,
    SEED,
    Range,
    atomic_write_text,
    check_output_dir,
    parse_command,
    save_resolved_config,
)
from deformernet.control.config import GraspArgs, GraspChoice
from deformernet.control.servo import EpisodeRecord, ServoConfig, ShapeServo, policy_arms
from deformernet.evaluation.episodes import (
    PAIR_ORACLE,
    grasp_nearest,
    graspable_points,
    pair_method_for,
    two_arm_episode,
)
from deformernet.evaluation.view import ViewOptions, check_view_options, make_viewer
from deformernet.geometry.io import CloudData, Intrinsics, read_cloud, write_cloud
from deformernet.geometry.validation import check_object_cloud
from deformernet.perception.segmentation import SegmentationConfig, segment_object
from deformernet.robots.calibration import Calibration
from deformernet.robots.cameras import (
    BUILTIN_CAMERAS,
    SensorConfig,
    frame_segmentation,
    make_camera,
)
from deformernet.robots.dvrk_ros import DvrkConfig, DvrkPsm, DvrkPsmPair
from deformernet.sim.objects import ObjectChoice, ObjectChoiceArgs, ObjectType, ObjectTypeArgs
from deformernet.sim.world import WorldConfig

ROBOT_METHODS = ("tool_position", "joint_positions", "move_tool")
CAMERA_METHODS = ("object_cloud",)


# -- shared input handling ------------------------------------------------------------------------
@dataclass
class CloudInput:
    """How cloud files are read (bags, depth PNGs) and whether raw scenes are segmented."""

    topic: str | None = None
    """PointCloud2 topic in a ROS bag (needed only when the bag has several)."""
    index: Annotated[int, Range(ge=-1_000_000_000, le=1_000_000_000)] = 0
    """Which message of the topic (0 = first, -1 = last)."""
    intrinsics: Annotated[tuple[float, float, float, float] | None, POSITIVE] = None
    """fx fy cx cy (pixels) for depth PNG inputs."""
    depth_scale: Annotated[float, Range(gt=0, le=1)] = 0.001
    """Metres per depth PNG unit (0.001 = millimetres)."""


def load_input_cloud(
    path: Path,
    name: str,
    inp: CloudInput,
    segmentation: SegmentationConfig | None,
) -> tuple[np.ndarray, dict[str, Any] | None]:
    """Read one cloud file; segment it if asked. Returns the points and the segmentation report."""
    k = None if inp.intrinsics is None else Intrinsics(*inp.intrinsics)
    try:
        data: CloudData = read_cloud(
            path, topic=inp.topic, index=inp.index, intrinsics=k, depth_scale=inp.depth_scale
        )
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"{name}: {exc}") from exc
    if segmentation is None:
        return check_object_cloud(data.points, f"{name} ({path})"), None
    try:
        seg = segment_object(data.points, data.colors, segmentation)
    except ValueError as exc:
        raise ValueError(f"{name} ({path}): {exc}") from exc
    return check_object_cloud(seg.points, f"{name} ({path}, segmented)"), seg.summary()


def _load_policy(checkpoint: Path | None, shape: str, stiffness: int):
    from deformernet.models.policy import load_policy
    from deformernet.models.zoo import resolve_checkpoint

    path = resolve_checkpoint(checkpoint, shape, stiffness)
    return load_policy(path), str(path)


def _predict(policy: Any, current: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """One displacement from a DeformerNet policy, a set_goal/predict object or a callable."""
    if callable(policy):
        dx = policy(current, goal)
    elif hasattr(policy, "set_goal") and hasattr(policy, "predict"):
        policy.set_goal(goal)
        dx = policy.predict(current)
    else:
        raise TypeError("policy: needs __call__(current, goal) or set_goal/predict")
    dx = np.asarray(dx, dtype=np.float64).reshape(-1)
    if dx.shape != (3,) or not np.isfinite(dx).all():
        raise ValueError(f"policy: returned {dx.tolist()}, expected 3 finite numbers (m)")
    return dx


# -- predict --------------------------------------------------------------------------------------
@dataclass
class PredictConfig:
    """Print the tool displacement DeformerNet predicts from a current and a goal cloud (JSON)."""

    current: Path
    """Current cloud file (.ply .pcd .npz .bag, rosbag2 folder, depth .png)."""
    goal: Path
    """Goal cloud file."""
    checkpoint: Path | None = None
    """Model folder (`deformernet train` output); default: the shipped model for --shape."""
    object: ObjectTypeArgs = field(default_factory=ObjectType)
    segment: bool = False
    """Segment both clouds with perception.segment_object (raw scene -> object) first."""
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    input: CloudInput = field(default_factory=CloudInput)


def predict_action(cfg: PredictConfig, policy: Any | None = None) -> dict[str, Any]:
    """The command's result as a dict: dx in metres and millimetres (and what was read)."""
    seg = cfg.segmentation.validate() if cfg.segment else None
    current, seg_c = load_input_cloud(cfg.current, "current", cfg.input, seg)
    goal, seg_g = load_input_cloud(cfg.goal, "goal", cfg.input, seg)
    source = "injected"
    if policy is None:
        policy, source = _load_policy(cfg.checkpoint, cfg.object.shape, cfg.object.stiffness)
    dx = _predict(policy, current, goal)
    out: dict[str, Any] = {
        "dx_m": [float(v) for v in dx],
        "dx_mm": [float(v) * 1000.0 for v in dx],
        "points": {"current": int(current.shape[0]), "goal": int(goal.shape[0])},
        "checkpoint": source,
    }
    if cfg.segment:
        out["segmentation"] = {"current": seg_c, "goal": seg_g}
    return out


def main_predict(argv: list[str] | None = None) -> None:
    cfg = parse_command(PredictConfig, argv, "predict")
    print(json.dumps(predict_action(cfg)))


# -- user classes ---------------------------------------------------------------------------------
def load_class(spec: str, what: str) -> type:
    """`package.module:Class` or `path/to/file.py:Class` -> the class; errors name the spec."""
    if ":" not in spec:
        raise ValueError(f"{what}: {spec!r} is not 'module:Class' (or 'path/file.py:Class')")
    mod_name, _, cls_name = spec.rpartition(":")
    if not mod_name or not cls_name:
        raise ValueError(f"{what}: {spec!r} is not 'module:Class' (or 'path/file.py:Class')")
    try:
        if mod_name.endswith(".py") or "/" in mod_name:
            path = Path(mod_name)
            if not path.is_file():
                raise FileNotFoundError(f"{what}: {path}: no such file")
            name = f"deformernet_user_{path.stem}"
            s = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(s)
            sys.modules[name] = module
            s.loader.exec_module(module)
        else:
            module = importlib.import_module(mod_name)
    except FileNotFoundError:
        raise
    except Exception as exc:
        raise ValueError(
            f"{what}: importing {mod_name!r} failed ({type(exc).__name__}: {exc})"
        ) from exc
    cls = getattr(module, cls_name, None)
    if cls is None:
        raise ValueError(f"{what}: module {mod_name!r} has no {cls_name!r}")
    return cls


def _instantiate(spec: str, what: str, methods: tuple[str, ...]) -> Any:
    cls = load_class(spec, what)
    try:
        obj = cls()
    except NotImplementedError as exc:
        raise ValueError(f"{what}: {spec} is not filled in yet ({exc})") from exc
    missing = [m for m in methods if not callable(getattr(obj, m, None))]
    if missing:
        raise ValueError(f"{what}: {spec} lacks {', '.join(missing)} (see robots/interface.py)")
    return obj


class SegmentingCamera:
    """Runs `segment_object` on every cloud of a camera that returns raw scenes."""

    def __init__(self, camera: Any, config: SegmentationConfig) -> None:
        self.camera = camera
        self.config = config
        self.last_segmentation: dict | None = None

    def object_cloud(self) -> np.ndarray:
        seg = segment_object(self.camera.object_cloud(), None, self.config)
        self.last_segmentation = seg.summary()
        return seg.points


# -- servo ----------------------------------------------------------------------------------------
@dataclass
class ServoCommandConfig(ViewOptions):
    """Run the shape-servo loop with a trained model on the simulator or on your robot."""

    goal: Path | None = None
    """Goal cloud file; required with a real robot. With --robot sim and no goal, a goal is made
    as in the env (the grasped point moved to a random target) and saved as OUT/goal.ply."""
    checkpoint: Path | None = None
    """Model folder or `shipped:NAME`; default: the shipped model for --shape/--stiffness. A
    two-arm model (`shipped:generalist_two_arm`) with --robot sim servoes a two-arm goal, both
    grasps chosen together from the clouds; with --robot dvrk it needs --dvrk.arm2."""
    robot: str = "sim"
    """'sim', 'dvrk' (a dVRK PSM over rosbridge: --dvrk.*; two PSMs with --dvrk.arm2), or
    'module:Class' / 'path/to/file.py:Class' implementing the Robot protocol (constructed with
    no arguments; see robots/driver_template.py)."""
    camera: str | None = None
    """'kinect', 'realsense', 'recorded' (--sensor.*; docs/real_robot.md), or 'module:Class'
    implementing Camera; default: the robot object itself (or the simulator)."""
    calibration: Path | None = None
    """Calibration JSON (`deformernet calibrate`): the camera-to-robot transform (and table)."""
    dvrk: DvrkConfig = field(default_factory=DvrkConfig)
    """--robot dvrk: rosbridge address, topics, motion limits and workspace box; --dvrk.arm2
    adds a second PSM (frames and tip gap: docs/real_robot.md, "Two arms")."""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    """--camera kinect/realsense/recorded: depth range, device, recording folders."""
    replay: Path | None = None
    """Replay recorded clouds as the camera: a folder of cloud files or a ROS bag."""
    segment: bool = False
    """Segment raw scene clouds (goal and every observation) with perception.segment_object;
    with --robot sim the simulator's raw RGB-D scene is segmented instead of its mask."""
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    input: CloudInput = field(default_factory=CloudInput)
    out: Annotated[Path, OUT_DIR] = Path("servo_out")
    """episode.json, goal.ply, clouds.npz (every observation, 1024 points) and moves.json."""
    object: ObjectChoiceArgs = field(default_factory=ObjectChoice)
    """The simulated object (--robot sim; `--object`: another family or a mesh file instead of
    the primitive) and the type of the shipped model when --checkpoint is not given."""
    seed: Annotated[int, SEED] = 0
    """Simulated object, manipulation point and goal; the same seed gives the same episode."""
    grasp: GraspArgs = field(default_factory=GraspChoice)
    """--robot sim: where the tool grasps (`--mp-method`, default auto: never the oracle) and
    its models."""
    servo: ServoConfig = field(default_factory=ServoConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    """Simulator settings (--robot sim)."""


def _sim_object(cfg: ServoCommandConfig, world_cfg: WorldConfig):
    """The episode's random stream (from --seed), a world of `world_cfg` and the object drawn
    from --object: what both simulated setups start from."""
    from deformernet.sim.world import SimWorld

    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(0x5E7,)))
    cfg.object.validate()
    world = SimWorld(world_cfg)
    return rng, world, cfg.object.sample(rng)


def _sim_setup(cfg: ServoCommandConfig):
    """A grasped simulated object, its camera, and the env-style goal (cloud, tool position)."""
    from deformernet.perception.sim_scene import SimSceneCamera
    from deformernet.robots.sim import SimCamera, SimRobot
    from deformernet.sim.goals import build_goal
    from deformernet.sim.objects import target_offset_range

    rng, world, params = _sim_object(cfg, cfg.world)
    initial = world.reset(params, seed=int(rng.integers(2**31)))
    rest = world.get_state()
    candidates = graspable_points(world)
    camera = SimSceneCamera(world) if cfg.segment else SimCamera(world)
    goal = build_goal(world, target_offset_range(params), rng, view=camera.object_cloud)
    goal_point, goal_cloud, goal_tool = goal.manipulation_point, goal.view, goal.tool_position
    goal_view = goal.observation
    from deformernet.control.manipulation_point import MPInputs, resolve_grasp  # torch: lazy

    selector, method, note = resolve_grasp(
        cfg.grasp,
        cfg.object.shape,
        cfg.object.stiffness,
        cfg.seed,
        generic=cfg.object.obj.object is not None,
    )
    grasp = goal_point
    if selector is not None:  # re-grasp where the selector chose, from the rest state
        selection = selector.select(
            MPInputs(
                initial_cloud=initial.cloud,
                goal_cloud=goal_view.cloud,
                candidates=candidates,
                initial_organized=initial.organized,
                goal_organized=goal_view.organized,
            )
        )
        grasp, _ = grasp_nearest(world, rest, candidates, selection.point)
    grasp_info = {
        "mp_method": method,
        "note": note,
        "grasp_point": grasp.tolist(),
        "mp_error_mm": float(np.linalg.norm(grasp - goal_point) * 1e3),
    }
    return world, SimRobot(world), camera, goal_cloud, goal_tool, params, grasp_info


def _sim_setup_two_arm(cfg: ServoCommandConfig):
    """`_sim_setup` for a two-arm model: a two-arm world, a two-arm goal (two points grasped
    and moved, `sim.goals.build_two_arm_goal`) and both grasps chosen together from the
    initial and goal clouds (`DEFAULT_PAIR_METHOD`; the goal's own pair only with --mp-method
    oracle)."""
    from deformernet.robots.sim import SimCamera, SimRobot

    if cfg.segment:
        raise ValueError("--segment: not offered with a two-arm model in the simulator")
    pair = pair_method_for(cfg.grasp.mp_method)
    rng, world, params = _sim_object(cfg, dataclasses.replace(cfg.world, arms=2))
    ep, _ = two_arm_episode(world, params, rng, pair, world_seed=int(rng.integers(2**31)))
    grasp_info = {
        "mp_method": ep.pair_method,
        "note": "two arms: both points chosen as a pair" if pair != PAIR_ORACLE else "oracle",
        "grasp_pair": ep.grasp_points.tolist(),
        "mp_errors_mm": ep.mp_errors_mm.tolist(),
    }
    goal_tool = ep.goal.tool_positions
    return world, SimRobot(world), SimCamera(world), ep.goal_cloud, goal_tool, params, grasp_info


def check_camera_options(cfg: ServoCommandConfig) -> None:
    """`--sensor.*` options act on the built-in cameras only: refuse them where they would be
    ignored (the simulator's camera, a replay, a camera class of your own)."""
    if cfg.replay is not None:
        used = f"--replay {cfg.replay}"  # replaces any camera
    elif cfg.camera in BUILTIN_CAMERAS:
        return
    else:
        default = "the simulated camera" if cfg.robot == "sim" else f"--robot {cfg.robot}'s camera"
        used = default if cfg.camera is None else f"--camera {cfg.camera}"
    for name in ("record", "recording"):
        if getattr(cfg.sensor, name) is not None:
            raise ValueError(
                f"--sensor.{name}: only the built-in cameras (--camera "
                f"{'|'.join(BUILTIN_CAMERAS)}) use it, not {used}; leave it out (every "
                "observation is kept in OUT/clouds.npz)"
            )


def check_robot_options(cfg: ServoCommandConfig) -> None:
    """`--dvrk.*` checked before anything connects or loads (one line naming the option), and
    `--dvrk.arm2` refused where no dVRK would use it."""
    if cfg.robot == "dvrk":
        cfg.dvrk.validate()
    elif cfg.dvrk.arm2 is not None:
        raise ValueError(
            f"--dvrk.arm2: only --robot dvrk uses it, not --robot {cfg.robot}; leave it out"
        )


def make_dvrk(config: DvrkConfig) -> DvrkPsm | DvrkPsmPair:
    """The dVRK driver `config` asks for: one PSM, or a two-arm pair with `arm2`."""
    return DvrkPsm(config) if config.arm2 is None else DvrkPsmPair.from_config(config)


def run_servo(cfg: ServoCommandConfig, policy: Any | None = None) -> dict[str, Any]:
    """Run one episode and write its record; `policy` overrides the checkpoint (tests)."""
    from deformernet.robots.files import FileCamera, recording_robot

    check_robot_options(cfg)
    check_camera_options(cfg)
    seg_cfg = cfg.segmentation.validate() if cfg.segment else None
    calibration = None if cfg.calibration is None else Calibration.load(cfg.calibration)
    if seg_cfg is not None and calibration is not None:  # robot-frame clouds: camera side up
        seg_cfg = frame_segmentation(seg_cfg, calibration)
    check_view_options(cfg)
    check_output_dir(cfg.out)
    source = "injected"
    if policy is None:
        policy, source = _load_policy(cfg.checkpoint, cfg.object.shape, cfg.object.stiffness)
    cfg.out.mkdir(parents=True, exist_ok=True)
    save_resolved_config(cfg.out, cfg)
    world = None
    info: dict[str, Any] = {"robot": cfg.robot, "checkpoint": source}
    goal_seg = None
    if cfg.robot == "sim":
        setup = _sim_setup_two_arm if policy_arms(policy) == 2 else _sim_setup
        world, robot, camera, goal_cloud, goal_tool, params, grasp_info = setup(cfg)
        info["object"] = params.to_dict()
        info["manipulation_point"] = grasp_info
        info["goal_tool_position"] = goal_tool.tolist()
        if cfg.goal is not None:
            goal_cloud, goal_seg = load_input_cloud(cfg.goal, "goal", cfg.input, seg_cfg)
            info["goal"] = str(cfg.goal)
        else:
            info["goal"] = f"generated (seed {cfg.seed})"
    else:
        if cfg.goal is None:
            raise ValueError("goal: --goal FILE is required with a real robot")
        goal_cloud, goal_seg = load_input_cloud(cfg.goal, "goal", cfg.input, seg_cfg)
        info["goal"] = str(cfg.goal)
        if cfg.robot == "dvrk":
            robot = make_dvrk(cfg.dvrk)
        else:
            robot = _instantiate(cfg.robot, "robot", ROBOT_METHODS)
        camera = None
    if cfg.replay is not None:
        replay = Path(cfg.replay)
        if replay.is_dir() and not (replay / "metadata.yaml").exists():
            camera = FileCamera.from_directory(replay, segmentation=seg_cfg)
        else:
            camera = FileCamera.from_rosbag(replay, cfg.input.topic, segmentation=seg_cfg)
    elif cfg.camera in BUILTIN_CAMERAS:
        try:
            camera = make_camera(cfg.camera, cfg.sensor, calibration, seg_cfg)
        except BaseException:
            if callable(getattr(robot, "close", None)) and cfg.robot != "sim":
                robot.close()
            raise
    elif cfg.camera is not None:
        camera = _instantiate(cfg.camera, "camera", CAMERA_METHODS)
        if seg_cfg is not None:
            camera = SegmentingCamera(camera, seg_cfg)
    elif camera is None:
        if not callable(getattr(robot, "object_cloud", None)):
            raise ValueError(
                f"camera: {cfg.robot} has no object_cloud(); give --camera module:Class or "
                "--replay FOLDER"
            )
        camera = SegmentingCamera(robot, seg_cfg) if seg_cfg is not None else robot
    write_cloud(cfg.out / "goal.ply", goal_cloud)
    recorder = recording_robot(robot, cfg.out / "moves.json")
    viewer = None
    try:
        viewer = make_viewer(cfg, "servo")
        rec = ShapeServo(policy, recorder, camera, cfg.servo, observer=viewer).run(goal_cloud)
    finally:
        close = getattr(robot, "close", None)
        if cfg.robot != "sim" and callable(close):
            close()  # a real arm holds its pose and disconnects, also on Ctrl-C
        if cfg.camera in BUILTIN_CAMERAS:
            camera.close()
        if viewer is not None:
            viewer.close()
        if world is not None:
            world.close()
    recorder.save(cfg.out / "moves.json")
    result = _episode_json(rec, info, goal_seg, getattr(camera, "last_segmentation", None))
    np.savez_compressed(
        cfg.out / "clouds.npz",
        observations=np.stack(rec.clouds).astype(np.float32),
        tool_path=np.stack(rec.tool_path),
    )
    atomic_write_text(cfg.out / "episode.json", json.dumps(result, indent=2) + "\n")
    return result


def _episode_json(
    rec: EpisodeRecord, info: dict, goal_seg: dict | None, last_seg: dict | None
) -> dict[str, Any]:
    return {
        **info,
        "summary": rec.summary(),
        "chamfer_paper": rec.chamfer_paper,
        "chamfer_mm": rec.chamfer_mm,
        "actions_m": [a.tolist() for a in rec.actions],
        "tool_path_m": [p.tolist() for p in rec.tool_path],
        "timings_s": rec.timings,
        "segmentation": {"goal": goal_seg, "last_observation": last_seg},
        "metric_note": "chamfer_paper: goal->current norm on 1024 FPS points (m); chamfer_mm: "
        "symmetric mean, mm",
    }


def main_servo(argv: list[str] | None = None) -> None:
    cfg = parse_command(ServoCommandConfig, argv, "servo")
    t = time.perf_counter()
    res = run_servo(cfg)
    s = res["summary"]
    print(
        f"{s['stop_reason']} after {s['steps']} steps: chamfer_mm {s['initial_chamfer_mm']:.2f} "
        f"-> {s['final_chamfer_mm']:.2f}, chamfer_paper {s['initial_chamfer_paper']:.3f} -> "
        f"{s['final_chamfer_paper']:.3f} ({time.perf_counter() - t:.1f} s)"
    )
    print(f"wrote {cfg.out}/episode.json, goal.ply, clouds.npz, moves.json")


__all__ = [
    "CloudInput",
    "PredictConfig",
    "ServoCommandConfig",
    "load_class",
    "main_predict",
    "main_servo",
    "predict_action",
    "run_servo",
]
