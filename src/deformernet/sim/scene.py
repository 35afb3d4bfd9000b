"""MjSpec assembly: table, the object's tetrahedral flex, the PSM's tool and the camera.

This and the other `sim` modules are the only places that import mujoco.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from deformernet.sim.noise import DepthNoiseConfig
from deformernet.sim.objects import ObjectParams, TetMesh, build_mesh

OBJECT_NAME = "object"
TOOL_BODY = "tool"
CAMERA_NAME = "depth_cam"


@dataclass
class SimConfig:
    """Physics settings measured in DESIGN.md 3 (discrete integrator, CG, 5 ms)."""

    timestep: float = 0.005
    solver: str = "CG"
    tolerance: float = 1e-6
    iterations: int = 100
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    flex_radius: float = 0.0005
    """Collision/render inflation of the flex surface; kept small so clouds sit on the surface."""
    damping: float = 0.02
    """Flex material damping (s); small, it only lets the object come to rest."""
    grasp_radius: float = 0.010
    """Surface vertices within this distance of the manipulation point are held by the tool."""
    grasp_min_vertices: int = 3
    """On coarse meshes the patch is widened to at least this many nearest surface vertices."""
    grasp_solref: tuple[float, float] = (0.0005, 1.0)
    grasp_solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)
    friction: float = 0.5


@dataclass
class CameraConfig:
    """Depth camera: pose as a look-at, vertical field of view, resolution."""

    position: tuple[float, float, float] = (0.24, -0.27, 0.27)
    target: tuple[float, float, float] = (0.0, 0.03, 0.03)
    fovy: float = 55.0
    width: int = 256
    height: int = 256
    table_margin: float = 0.005
    """Points closer than this to the table top are dropped (the original's 5 mm)."""
    noise: DepthNoiseConfig | None = None
    """Sensor noise on the depth image before unprojection (sim/noise.py); None = clean."""


@dataclass
class SceneConfig:
    sim: SimConfig = field(default_factory=SimConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)


def look_at_xyaxes(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """MuJoCo camera x and y axes for a camera at `position` looking at `target` (z up)."""
    f = np.asarray(target, float) - np.asarray(position, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(-f, x)
    return np.concatenate([x, y])


@dataclass
class BuiltScene:
    """A compiled scene and the index maps the world needs to read it."""

    model: mujoco.MjModel
    mesh: TetMesh
    params: ObjectParams
    surface: np.ndarray
    """Indices of the object's surface vertices."""
    grasp_eq: dict[int, int]
    """Surface vertex index -> equality id of its (inactive) connect constraint to the tool."""
    flex_id: int
    tool_body: int
    tool_mocap: int
    camera_id: int
    table_geom: int


def _flexcomp_xml(mesh: TetMesh, params: ObjectParams, sim: SimConfig) -> str:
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


def build_scene(
    params: ObjectParams,
    config: SceneConfig | None = None,
    mesh: TetMesh | None = None,
    edit_spec: Callable[[mujoco.MjSpec], None] | None = None,
) -> BuiltScene:
    """Compile the world for one object; the PSM itself is kinematic (a mocap tool).

    Custom scenes (e.g. `sim.retraction_scene`) pass their own object `mesh` (default: the
    primitive's `build_mesh(params)`) and `edit_spec`, called on the spec before it is compiled
    to add extra bodies such as rigid meshes.
    """
    cfg = config or SceneConfig()
    sim, cam = cfg.sim, cfg.camera
    mesh = build_mesh(params) if mesh is None else mesh
    xy = look_at_xyaxes(np.array(cam.position), np.array(cam.target))
    g = " ".join(str(v) for v in sim.gravity)
    xml = f"""
<mujoco model="deformernet">
  <option timestep="{sim.timestep}" integrator="discrete" solver="{sim.solver}"
          tolerance="{sim.tolerance}" iterations="{sim.iterations}" gravity="{g}"/>
  <visual><global offwidth="{max(640, cam.width)}" offheight="{max(480, cam.height)}"/>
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
    <camera name="{CAMERA_NAME}" pos="{" ".join(map(str, cam.position))}"
            xyaxes="{" ".join(f"{v:.6f}" for v in xy)}" fovy="{cam.fovy}"/>
    <body name="{TOOL_BODY}" mocap="true" pos="0 0 0.3">
      <geom name="tool_shaft" type="capsule" fromto="0 0 0.012 0 0 0.35" size="0.0042"
            rgba="0.25 0.25 0.28 1" contype="0" conaffinity="0"/>
      <geom name="tool_jaw_a" type="box" pos="0.0025 0 0.006" size="0.0012 0.0025 0.006"
            rgba="0.55 0.55 0.6 1" contype="0" conaffinity="0"/>
      <geom name="tool_jaw_b" type="box" pos="-0.0025 0 0.006" size="0.0012 0.0025 0.006"
            rgba="0.55 0.55 0.6 1" contype="0" conaffinity="0"/>
    </body>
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
    grasp_names = []
    for i in surface:
        if int(i) in fixed:
            continue
        eq = spec.add_equality()
        eq.type = mujoco.mjtEq.mjEQ_CONNECT
        eq.objtype = mujoco.mjtObj.mjOBJ_BODY
        eq.name = f"grasp_{int(i)}"
        eq.name1 = f"{OBJECT_NAME}_{int(i)}"
        eq.name2 = TOOL_BODY
        eq.active = False
        eq.solref = list(sim.grasp_solref)
        eq.solimp = [*sim.grasp_solimp, 0.5, 2.0]
        grasp_names.append((int(i), eq.name))
    if edit_spec is not None:
        edit_spec(spec)
    model = spec.compile()
    grasp_eq = {
        i: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, name) for i, name in grasp_names
    }
    tool_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TOOL_BODY)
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
    )
