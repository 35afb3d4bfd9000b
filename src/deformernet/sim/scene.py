"""MjSpec assembly: table, the object's tetrahedral flex, the PSM's tool and the camera.

This and the other `sim` modules are the only places that import mujoco.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import mujoco
import numpy as np
import tyro

from deformernet.config import COORDINATE, POSITIVE, Range, unbounded
from deformernet.geometry.mesh import TetMesh
from deformernet.geometry.mesh_io import quat_to_matrix
from deformernet.geometry.validation import check_vector
from deformernet.sim.noise import DepthNoiseConfig
from deformernet.sim.objects import ObjectSpec, build_mesh

OBJECT_NAME = "object"
TOOL_BODY = "tool"
SECOND_TOOL_BODY = "tool_2"
CAMERA_NAME = "depth_cam"
SECOND_CAMERA_NAME = "depth_cam_2"


@dataclass
class SimConfig:
    """Physics settings measured in docs/design.md 4 (discrete integrator, CG, 5 ms)."""

    timestep: Annotated[float, Range(gt=0, le=1)] = 0.005
    solver: str = "CG"
    tolerance: Annotated[float, Range(ge=0, le=1)] = 1e-6
    iterations: Annotated[int, Range(ge=1, le=1_000_000)] = 100
    gravity: Annotated[tuple[float, float, float], Range(ge=-1000, le=1000)] = (0.0, 0.0, -9.81)
    flex_radius: Annotated[float, Range(ge=0, le=0.1)] = 0.0005
    """Collision/render inflation of the flex surface; kept small so clouds sit on the surface."""
    damping: Annotated[float, Range(ge=0, le=100)] = 0.02
    """Flex material damping (s); small, it only lets the object come to rest."""
    grasp_radius: Annotated[float, Range(gt=0, le=1)] = 0.010
    """Surface vertices within this distance of the manipulation point are held by the tool."""
    grasp_min_vertices: Annotated[int, Range(ge=1, le=10_000)] = 3
    """On coarse meshes the patch is widened to at least this many nearest surface vertices."""
    grasp_solref: Annotated[
        tuple[float, float],
        unbounded("MuJoCo solref: (time constant, damping ratio) or negative (stiffness, damping)"),
    ] = (0.0005, 1.0)
    grasp_solimp: Annotated[tuple[float, float, float], Range(gt=0, le=1)] = (0.99, 0.999, 0.001)
    friction: Annotated[float, Range(ge=0, le=10)] = 0.5


CAMERA_PRESETS: dict[str, dict[str, float]] = {
    # Nominal pinhole intrinsics from the vendors' published depth fields of view and
    # resolutions (fx = w / 2 / tan(hfov / 2), fy = h / 2 / tan(vfov / 2), principal point at the
    # image centre); a calibrated device differs by a few pixels. Sources in docs/objects.md.
    "azure-kinect-nfov": {"width": 640, "height": 576, "hfov": 75.0, "vfov": 65.0},
    "realsense-d435": {"width": 1280, "height": 720, "hfov": 87.0, "vfov": 58.0},
    "realsense-d405": {"width": 1280, "height": 720, "hfov": 87.0, "vfov": 58.0},
}
"""Depth-camera presets: resolution and fields of view (degrees)."""


@dataclass
class CameraConfig:
    """Depth camera: pose (look-at, quaternion or 4x4 matrix), pinhole intrinsics, resolution.

    Pose: `position` + `target` (+ `up`, `roll_deg`) by default; `quaternion` (with `position`)
    or `matrix` / `pose_file` (camera-to-world) replace the look-at. Intrinsics: `fovy` (square
    pixels, centred principal point) unless `fx` (and `fy`, `cx`, `cy`) or a `preset` are given.
    """

    position: Annotated[tuple[float, float, float], COORDINATE] = (0.24, -0.27, 0.27)
    target: Annotated[tuple[float, float, float], COORDINATE] = (0.0, 0.03, 0.03)
    fovy: Annotated[float, Range(gt=0, lt=180)] = 55.0
    width: Annotated[int, Range(ge=8, le=4096)] = 256
    height: Annotated[int, Range(ge=8, le=4096)] = 256
    table_margin: Annotated[float, Range(ge=0, le=1)] = 0.005
    """Points closer than this to the table top are dropped (the original's 5 mm)."""
    noise: DepthNoiseConfig | None = None
    """Sensor noise on the depth image before unprojection (sim/noise.py); None = clean."""
    up: Annotated[
        tuple[float, float, float] | None, unbounded("a direction; its length does not matter")
    ] = None
    """Look-at up vector (default +z)."""
    roll_deg: Annotated[float | None, Range(ge=-360, le=360)] = None
    """Look-at roll about the viewing axis (degrees, positive turns the image clockwise)."""
    quaternion: Annotated[
        tuple[float, float, float, float] | None,
        unbounded("an orientation (w x y z), normalised where it is used"),
    ] = None
    """Orientation (w, x, y, z) of the camera frame in the world, with `position`."""
    matrix: Annotated[
        tuple[float, ...] | None,
        unbounded("the entries of a 4x4 pose; its rotation is checked where it is used"),
    ] = None
    """16 numbers, row-major 4x4 camera-to-world transform (replaces position and target)."""
    pose_file: Path | None = None
    """Calibration file with the camera-to-world 4x4 matrix: JSON (a 4x4 list, or under key
    'matrix' / 'T_world_camera'), .npy, or 16 numbers in a text file."""
    frame: Literal["opengl", "opencv"] | None = None
    """Axes of `quaternion` / `matrix` / `pose_file`: 'opengl' (MuJoCo: x right, y up, looking
    along -z; the default) or 'opencv' (x right, y down, looking along +z)."""
    preset: str | None = None
    """A depth camera's intrinsics and resolution: azure-kinect-nfov, realsense-d435,
    realsense-d405 (fills width, height, fx, fy, cx, cy)."""
    preset_scale: Annotated[float | None, Range(gt=0, le=16)] = None
    """Scales a preset's resolution and intrinsics (0.25 renders a D435 at 320 x 180)."""
    fx: Annotated[float | None, POSITIVE] = None
    """Focal length in pixels (horizontal); None uses `fovy`."""
    fy: Annotated[float | None, POSITIVE] = None
    cx: Annotated[float | None, Range(ge=0, le=16384)] = None
    """Principal point (pixels from the left edge; default the image centre)."""
    cy: Annotated[float | None, Range(ge=0, le=16384)] = None
    """Principal point (pixels from the top edge)."""
    jitter_mm: Annotated[
        float | None, Range(ge=0, le=1000), tyro.conf.arg(aliases=("--camera-jitter-mm",))
    ] = None
    """Per-episode random camera offset: each axis U(-j, j) mm, seeded by the episode seed."""
    jitter_deg: Annotated[
        float | None, Range(ge=0, le=180), tyro.conf.arg(aliases=("--camera-jitter-deg",))
    ] = None
    """Per-episode random rotation about a random axis, U(-j, j) degrees, seeded."""

    def __post_init__(self) -> None:
        if self.preset is not None:
            if self.preset not in CAMERA_PRESETS:
                raise ValueError(
                    f"camera.preset: unknown {self.preset!r}; choose one of "
                    f"{', '.join(CAMERA_PRESETS)}"
                )
            p = CAMERA_PRESETS[self.preset]
            s = 1.0 if self.preset_scale is None else float(self.preset_scale)
            if not (s > 0):
                raise ValueError(f"camera.preset_scale: must be positive, got {s}")
            self.width, self.height = int(round(p["width"] * s)), int(round(p["height"] * s))
            if self.fx is None:
                self.fx = self.width / 2 / math.tan(math.radians(p["hfov"]) / 2)
            if self.fy is None:
                self.fy = self.height / 2 / math.tan(math.radians(p["vfov"]) / 2)

    def validate(self) -> None:
        """One-line errors naming the camera option."""
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or not (8 <= v <= 4096):
                raise ValueError(f"camera.{name}: must be an integer in [8, 4096], got {v!r}")
        if not (0.0 < self.fovy < 180.0):
            raise ValueError(f"camera.fovy: must be in (0, 180) degrees, got {self.fovy}")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"camera.{name}: focal length must be positive pixels, got {v}")
        if self.fx is None and any(getattr(self, k) is not None for k in ("fy", "cx", "cy")):
            raise ValueError("camera.fx: give fx (focal length in pixels) with fy/cx/cy")
        for name in ("jitter_mm", "jitter_deg"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"camera.{name}: must be >= 0, got {v}")
        given = [k for k in ("quaternion", "matrix", "pose_file") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"camera: give one of quaternion, matrix, pose_file, not {given}")
        if given and (self.up is not None or self.roll_deg is not None):
            raise ValueError(f"camera: up/roll_deg belong to the look-at pose, not to {given[0]}")
        camera_pose(self)

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels; from `fovy` when no focal length is given."""
        w, h = self.width, self.height
        if self.fx is None:
            f = 0.5 * h / np.tan(np.deg2rad(self.fovy) / 2)
            return f, f, w / 2, h / 2
        fy = self.fx if self.fy is None else self.fy
        cx = w / 2 if self.cx is None else self.cx
        cy = h / 2 if self.cy is None else self.cy
        return float(self.fx), float(fy), float(cx), float(cy)


_OPENCV_TO_GL = np.diag([1.0, -1.0, -1.0])


def read_pose_file(path: Path) -> np.ndarray:
    """The 4x4 camera-to-world matrix in a calibration file (JSON, .npy or 16 numbers)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"camera.pose_file: {p} does not exist")
    try:
        if p.suffix.lower() == ".npy":
            m = np.load(p, allow_pickle=False)
        elif p.suffix.lower() == ".json":
            data = json.loads(p.read_text())
            if isinstance(data, dict):
                key = next((k for k in ("matrix", "T_world_camera") if k in data), None)
                if key is None:
                    raise ValueError("no 'matrix' or 'T_world_camera' key")
                data = data[key]
            m = np.asarray(data, dtype=np.float64)
        else:
            m = np.array(p.read_text().replace(",", " ").split(), dtype=np.float64)
        m = np.asarray(m, dtype=np.float64).reshape(4, 4)
    except (ValueError, OSError) as exc:
        raise ValueError(f"camera.pose_file: {p} holds no 4x4 matrix ({exc})") from None
    return m


def _check_rotation(rot: np.ndarray, what: str) -> np.ndarray:
    if not np.isfinite(rot).all() or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-4):
        raise ValueError(f"camera.{what}: the rotation part is not orthonormal")
    if np.linalg.det(rot) < 0:
        raise ValueError(f"camera.{what}: the rotation part is a reflection (det < 0)")
    return rot


def camera_pose(cam: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """(position, rotation) of the camera in the world; the rotation's columns are MuJoCo's
    camera axes (x right, y up, looking along -z)."""
    flip = _OPENCV_TO_GL if cam.frame == "opencv" else np.eye(3)
    if cam.matrix is not None or cam.pose_file is not None:
        what = "matrix" if cam.matrix is not None else "pose_file"
        if cam.matrix is not None:
            if len(cam.matrix) != 16:
                raise ValueError(f"camera.matrix: needs 16 numbers, got {len(cam.matrix)}")
            m = np.asarray(cam.matrix, dtype=np.float64).reshape(4, 4)
        else:
            m = read_pose_file(cam.pose_file)
        if not np.isfinite(m).all():
            raise ValueError(f"camera.{what}: contains NaN or infinity")
        if not np.allclose(m[3], [0, 0, 0, 1]):
            raise ValueError(f"camera.{what}: the last row must be 0 0 0 1")
        return m[:3, 3].copy(), _check_rotation(m[:3, :3], what) @ flip
    pos = check_vector(cam.position, "camera.position")
    if cam.quaternion is not None:
        q = np.asarray(cam.quaternion, dtype=np.float64)
        if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
            raise ValueError(f"camera.quaternion: need 4 finite numbers (w x y z), got {q}")
        return pos, quat_to_matrix(q) @ flip
    xy = look_at_xyaxes(pos, np.asarray(cam.target), cam.up, cam.roll_deg)
    x, y = xy[:3], xy[3:]
    return pos, np.stack([x, y, np.cross(x, y)], axis=1)


@dataclass
class SecondCameraConfig(CameraConfig):
    """A second depth camera: the same options as the first (without the first's short
    `--camera-jitter-*` aliases); by default the first's pose mirrored across the object's long
    axis."""

    position: tuple[float, float, float] = (-0.24, -0.27, 0.27)
    jitter_mm: float | None = None
    """Per-episode random camera offset: each axis U(-j, j) mm, seeded by the episode seed."""
    jitter_deg: float | None = None
    """Per-episode random rotation about a random axis, U(-j, j) degrees, seeded."""


@dataclass
class SceneConfig:
    sim: SimConfig = field(default_factory=SimConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    cameras: Annotated[int, Range(ge=1, le=2)] = 1
    """1: one depth camera; 2: also `camera2`, its object cloud fused with the first's (both in
    the world frame) before sampling, as `robots.cameras.FusedCamera` fuses two calibrated
    devices."""
    camera2: SecondCameraConfig = field(default_factory=SecondCameraConfig)
    """The second camera (used with `cameras` 2)."""


def look_at_xyaxes(
    position: np.ndarray,
    target: np.ndarray,
    up: tuple[float, float, float] | None = None,
    roll_deg: float | None = None,
) -> np.ndarray:
    """MuJoCo camera x and y axes for a camera at `position` looking at `target` (z up unless
    `up` is given), turned by `roll_deg` about the viewing axis."""
    f = check_vector(target, "camera.target") - check_vector(position, "camera.position")
    if np.linalg.norm(f) < 1e-9:
        raise ValueError("camera.target: must differ from camera.position")
    f /= np.linalg.norm(f)
    upv = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
    if up is not None and (not np.isfinite(upv).all() or np.linalg.norm(upv) < 1e-9):
        raise ValueError(f"camera.up: must be a non-zero vector, got {up}")
    x = np.cross(f, upv)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(-f, x)
    if roll_deg:
        a = math.radians(roll_deg)
        x, y = math.cos(a) * x + math.sin(a) * y, -math.sin(a) * x + math.cos(a) * y
    return np.concatenate([x, y])


def _camera_xml(cam: CameraConfig, name: str = CAMERA_NAME) -> str:
    """The camera element: the original look-at string for the default pose and intrinsics."""
    plain = all(
        getattr(cam, k) is None
        for k in ("up", "roll_deg", "quaternion", "matrix", "pose_file", "fx")
    )
    if plain:
        xy = look_at_xyaxes(np.array(cam.position), np.array(cam.target))
        return (
            f'<camera name="{name}" pos="{" ".join(map(str, cam.position))}"\n'
            f'            xyaxes="{" ".join(f"{v:.6f}" for v in xy)}" fovy="{cam.fovy}"/>'
        )
    pos, rot = camera_pose(cam)
    xy = np.concatenate([rot[:, 0], rot[:, 1]])
    attrs = (
        f'name="{name}" pos="{" ".join(f"{v:.9g}" for v in pos)}" '
        f'xyaxes="{" ".join(f"{v:.9f}" for v in xy)}"'
    )
    if cam.fx is None:
        return f'<camera {attrs} fovy="{cam.fovy}"/>'
    fx, fy, cx, cy = cam.intrinsics()
    w, h = cam.width, cam.height
    # MuJoCo's principal offset moves the image content the other way (measured): u = w/2 -
    # px + fx X/Z, so px = w/2 - cx, py = h/2 - cy. Sensor size is arbitrary (10 um pixels).
    return (
        f'<camera {attrs} resolution="{w} {h}" sensorsize="{w * 1e-5:.9g} {h * 1e-5:.9g}" '
        f'focalpixel="{fx:.9g} {fy:.9g}" principalpixel="{w / 2 - cx:.9g} {h / 2 - cy:.9g}"/>'
    )


@dataclass
class BuiltScene:
    """A compiled scene and the index maps the world needs to read it."""

    model: mujoco.MjModel
    mesh: TetMesh
    params: ObjectSpec
    surface: np.ndarray
    """Indices of the object's surface vertices."""
    grasp_eq: dict[int, int]
    """Surface vertex index -> equality id of its (inactive) connect constraint to the tool."""
    flex_id: int
    tool_body: int
    tool_mocap: int
    camera_id: int
    table_geom: int
    second_camera_id: int | None = None
    """The second camera's id (SceneConfig.cameras 2), else None."""
    tool_body2: int | None = None
    """The second arm's tool body (built with `tools` 2), else None."""
    tool_mocap2: int | None = None
    grasp_eq2: dict[int, int] | None = None
    """Surface vertex index -> equality id of its (inactive) connect constraint to the second
    tool (`tools` 2), else None."""


def _flexcomp_xml(mesh: TetMesh, params: ObjectSpec, sim: SimConfig) -> str:
    pts = " ".join(f"{v:.7f}" for v in mesh.vertices.ravel())
    els = " ".join(str(int(v)) for v in mesh.tets.ravel())
    pins = " ".join(str(int(i)) for i in mesh.fixed)
    mass = float(mesh.lumped_masses(params.density).sum())
    return f"""
    <flexcomp name="{OBJECT_NAME}" type="direct" dim="3" dof="full" point="{pts}"
              element="{els}" radius="{sim.flex_radius}" mass="{mass:.8f}" rgba="0.85 0.55 0.35 1">
      <elasticity young="{params.young:.6f}" poisson="{params.poisson}" damping="{sim.damping}"/>
      <contact selfcollide="none" condim="3" friction="{sim.friction}" solref="0.005 1"/>
      <pin id="{pins}"/>
    </flexcomp>"""


def _tool_xml(name: str) -> str:
    """One arm's mocap tool: a shaft and two jaws, named after its body `name`."""
    return f"""<body name="{name}" mocap="true" pos="0 0 0.3">
      <geom name="{name}_shaft" type="capsule" fromto="0 0 0.012 0 0 0.35" size="0.0042"
            rgba="0.25 0.25 0.28 1" contype="0" conaffinity="0"/>
      <geom name="{name}_jaw_a" type="box" pos="0.0025 0 0.006" size="0.0012 0.0025 0.006"
            rgba="0.55 0.55 0.6 1" contype="0" conaffinity="0"/>
      <geom name="{name}_jaw_b" type="box" pos="-0.0025 0 0.006" size="0.0012 0.0025 0.006"
            rgba="0.55 0.55 0.6 1" contype="0" conaffinity="0"/>
    </body>"""


def build_scene(
    params: ObjectSpec,
    config: SceneConfig | None = None,
    mesh: TetMesh | None = None,
    edit_spec: Callable[[mujoco.MjSpec], None] | None = None,
    tools: int = 1,
) -> BuiltScene:
    """Compile the world for one object; the PSM itself is kinematic (a mocap tool).

    Custom scenes (e.g. `sim.retraction_scene`) pass their own object `mesh` (default: the
    primitive's `build_mesh(params)`) and `edit_spec`, called on the spec before it is compiled
    to add extra bodies such as rigid meshes. `tools` 2 adds a second arm's tool body and its
    own set of per-vertex grasp constraints (`WorldConfig.arms` 2); 1 builds today's scene.
    """
    if tools not in (1, 2):
        raise ValueError(f"--world.arms: 1 or 2, got {tools!r}")
    cfg = config or SceneConfig()
    sim, cam = cfg.sim, cfg.camera
    mesh = build_mesh(params) if mesh is None else mesh
    cam.validate()
    if cfg.cameras not in (1, 2):
        raise ValueError(f"--world.scene.cameras: 1 or 2, got {cfg.cameras!r}")
    if cfg.cameras == 2:
        cfg.camera2.validate()
        w = max(cam.width, cfg.camera2.width)
        h = max(cam.height, cfg.camera2.height)
    else:
        w, h = cam.width, cam.height
    g = " ".join(str(v) for v in sim.gravity)
    xml = f"""
<mujoco model="deformernet">
  <option timestep="{sim.timestep}" integrator="discrete" solver="{sim.solver}"
          tolerance="{sim.tolerance}" iterations="{sim.iterations}" gravity="{g}"/>
  <visual><global offwidth="{max(640, w)}" offheight="{max(480, h)}"/>
    <quality shadowsize="2048"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.80" rgb2="0.72 0.72 0.70"
             width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.3 -0.3 1.0" dir="-0.3 0.3 -1" diffuse="0.8 0.8 0.8"/>
    <light pos="-0.4 0.4 0.8" dir="0.4 -0.4 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="table" type="plane" size="0.6 0.6 0.01" material="table" friction="{sim.friction}"/>
    {_camera_xml(cam)}
    {_camera_xml(cfg.camera2, SECOND_CAMERA_NAME) if cfg.cameras == 2 else ""}
    {_tool_xml(TOOL_BODY)}
    {_tool_xml(SECOND_TOOL_BODY) if tools == 2 else ""}
    {_flexcomp_xml(mesh, params, sim)}
  </worldbody>
</mujoco>"""
    spec = mujoco.MjSpec.from_string(xml)
    flex = spec.flexes[0]
    flex.elastic3d = 1  # Stable Neo-Hookean: the default 3D material collapses at 1 kPa.
    masses = mesh.lumped_masses(params.density)
    fixed = set(int(i) for i in mesh.fixed)
    for i, m in enumerate(masses):
        if i in fixed:
            continue
        body = spec.body(f"{OBJECT_NAME}_{i}")
        body.mass = float(max(m, 1e-7))
        inertia = max(m, 1e-7) * 1e-6
        body.inertia = [inertia, inertia, inertia]
        body.explicitinertial = True
    surface = mesh.surface_vertices()

    def add_grasps(prefix: str, tool: str) -> list[tuple[int, str]]:
        """One inactive connect constraint per free surface vertex to `tool`: (vertex, name)."""
        names = []
        for i in surface:
            if int(i) in fixed:
                continue
            eq = spec.add_equality()
            eq.type = mujoco.mjtEq.mjEQ_CONNECT
            eq.objtype = mujoco.mjtObj.mjOBJ_BODY
            eq.name = f"{prefix}_{int(i)}"
            eq.name1 = f"{OBJECT_NAME}_{int(i)}"
            eq.name2 = tool
            eq.active = False
            eq.solref = list(sim.grasp_solref)
            eq.solimp = [*sim.grasp_solimp, 0.5, 2.0]
            names.append((int(i), eq.name))
        return names

    grasp_names = add_grasps("grasp", TOOL_BODY)
    # After the first set, so the first arm's equality ids stay as they were.
    grasp_names2 = add_grasps("grasp2", SECOND_TOOL_BODY) if tools == 2 else []
    if edit_spec is not None:
        edit_spec(spec)
    model = spec.compile()
    grasp_eq = {
        i: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, name) for i, name in grasp_names
    }
    tool_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TOOL_BODY)
    tool_body2 = (
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, SECOND_TOOL_BODY) if tools == 2 else None
    )
    return BuiltScene(
        model=model,
        mesh=mesh,
        params=params,
        surface=surface,
        grasp_eq=grasp_eq,
        flex_id=0,
        tool_body=tool_body,
        tool_mocap=int(model.body_mocapid[tool_body]),
        camera_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME),
        table_geom=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table"),
        second_camera_id=(
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, SECOND_CAMERA_NAME)
            if cfg.cameras == 2
            else None
        ),
        tool_body2=tool_body2,
        tool_mocap2=None if tool_body2 is None else int(model.body_mocapid[tool_body2]),
        grasp_eq2=(
            {i: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, n) for i, n in grasp_names2}
            if tools == 2
            else None
        ),
    )
