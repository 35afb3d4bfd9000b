"""The tissue-wrapping scene: a thin tissue sheet to be wrapped over a rigid vessel.

Layout, in the world frame of the other scenes (table z = 0, first PSM's remote centre of motion
at (0, 0.05, 0.20), the second's at (0, -0.05, 0.20), the standard camera):

- **Vessel**: a rigid, static capsule geom (`VESSEL`: radius 1 cm, cylinder part 8 cm long,
  hemispherical caps beyond) with its axis along x at height 1.5 cm, fixed above the table: its
  underside is 5 mm above the table top.
- **Sheet**: a box flex (`SHEET_DIMS`: 6 cm wide along x, 10 cm long along y, 3 mm thick, tissue
  density) lying flat on the table, under the vessel and beside it. Its **pinned edge is the +y
  end face at y = +3 cm** (the hinge, beyond the vessel); the sheet passes under the vessel and
  its **free edge is the -y end at y = -7 cm**, towards the camera. Wrapping lifts the free edge
  up the vessel's -y side, over its top and down its +y side (`WRAP_DIRECTION` is -y: the side of
  the vessel the free part lies on). The vessel's height is chosen so that a circle of radius
  `r + WRAP_OFFSET` about its axis just touches the sheet's top face below the axis: the sheet's
  top is 2 mm under the vessel at rest, and a wrapped sheet runs 2 mm off its surface.

`WorldConfig(scene_builder=SCENE_BUILDER)` makes `SimWorld` build this scene for any box
`ObjectSpec` (`sheet_params` gives the default sheet); the builder takes `tools`, so
`WorldConfig(arms=2)` works too (`wrapping_world_config(arms=2)`).

The goal (`wrap_goal`) is inferred from the vessel: the sheet's free part is rolled onto the
cylinder of radius `r + offset` about the vessel's axis, keeping arclength along the wrap
direction. The success measure (`coverage`, `wrap_coverage`) casts rays outward from the vessel's
upward-facing half (or any arc) and counts those that hit the tissue's surface mesh within 1 cm:
success is `coverage >= COVERAGE_SUCCESS` (95 %). docs/retraction.md, "Tissue wrapping".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from deformernet.geometry.mesh import TetMesh
from deformernet.sim.objects import ObjectSpec, box_mesh, tissue_spec
from deformernet.sim.scene import BuiltScene, CameraConfig, SceneConfig, build_scene
from deformernet.sim.world import WorldConfig

VESSEL_GEOM = "vessel"
SCENE_BUILDER = "deformernet.sim.wrapping_scene:build_wrapping_scene"

SHEET_DIMS = {"width": 0.06, "length": 0.10, "thickness": 0.003}
"""The tissue sheet (m): width along x (the vessel's axis), length along y (the wrap
direction), thickness."""
SHEET_HINGE_Y = 0.03
"""y of the sheet's pinned (+y) end face; the free edge is at SHEET_HINGE_Y - length."""
WRAP_OFFSET = 0.002
"""Gap (m) between the vessel's surface and the wrapped sheet's inner (top) face in the goal."""
WRAP_DIRECTION = (0.0, -1.0, 0.0)
"""Horizontal direction from the vessel's axis to the sheet's free part."""
MAX_WRAP_ANGLE = 1.75 * math.pi
"""The goal rolls the sheet at most this far around the vessel (from straight below the axis);
beyond it the sheet goes on straight along the tangent. The default sheet reaches ~300 deg."""
COVERAGE_DISTANCE = 0.01
"""A ray from the vessel's surface counts as covered if it meets the tissue within this (m)."""
COVERAGE_SUCCESS = 0.95
"""Wrapping succeeds when at least this fraction of the measured vessel surface is covered."""
COVERAGE_MARGIN = 0.005
"""The measured band of the vessel stops this far (m) inside the sheet's width at each end."""


@dataclass(frozen=True)
class Vessel:
    """A cylinder-like vessel: the straight part of a capsule (caps not measured)."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.015)
    """World position of the middle of the axis (m)."""
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    """Unit direction of the axis."""
    radius: float = 0.010
    length: float = 0.08
    """Length of the straight (cylinder) part; the capsule's caps add a radius at each end."""

    def frame(self) -> tuple[np.ndarray, np.ndarray]:
        """The centre and the unit axis as arrays."""
        a = np.asarray(self.axis, dtype=np.float64)
        return np.asarray(self.center, dtype=np.float64), a / np.linalg.norm(a)


VESSEL = Vessel(
    center=(0.0, 0.0, SHEET_DIMS["thickness"] + WRAP_OFFSET + 0.010), radius=0.010, length=0.08
)
"""The scene's vessel: its axis 1.5 cm above the table, so its underside clears the sheet's top
by `WRAP_OFFSET`."""
COVERAGE_BAND = (
    -SHEET_DIMS["width"] / 2 + COVERAGE_MARGIN,
    SHEET_DIMS["width"] / 2 - COVERAGE_MARGIN,
)
"""The axial range (m, along the axis from the vessel's centre) that `wrap_coverage` measures:
the span of the sheet's width, less `COVERAGE_MARGIN` at each end."""


# ----------------------------------------------------------------------------------------------
# The scene
# ----------------------------------------------------------------------------------------------


def sheet_params(
    young: float = 5000.0, target_vertices: int = 300, dims: dict[str, float] | None = None
) -> ObjectSpec:
    """The wrapping sheet as an ObjectSpec: a box flex of tissue density (`SHEET_DIMS`)."""
    return tissue_spec(young, target_vertices, dict(dims or SHEET_DIMS))


def sheet_mesh(params: ObjectSpec) -> TetMesh:
    """The box mesh turned half a turn about z (its pinned face to +y), flat on the table, its
    pinned face at y = `SHEET_HINGE_Y`, centred on x = 0."""
    if params.family != "box":
        raise ValueError(
            f"wrapping scene: the tissue sheet is a box flex, got family {params.family!r}"
        )
    d = params.dims
    base = box_mesh(d["width"], d["length"], d["thickness"], params.target_vertices)
    v = base.vertices.copy()
    # A half turn about z keeps the tets' orientation and moves the fixed (-y) face to +y.
    v[:, 0], v[:, 1] = -v[:, 0], -v[:, 1]
    v[:, 1] += SHEET_HINGE_Y - d["length"] / 2
    return TetMesh(v, base.tets.copy(), base.fixed.copy())


def _capsule_quat(axis: np.ndarray) -> list[float]:
    """Quaternion (w, x, y, z) turning the capsule's local z onto `axis`."""
    z = np.array([0.0, 0.0, 1.0])
    a = axis / np.linalg.norm(axis)
    c = float(z @ a)
    if c < -1.0 + 1e-12:
        return [0.0, 1.0, 0.0, 0.0]
    v = np.cross(z, a)
    q = np.array([1.0 + c, *v])
    return (q / np.linalg.norm(q)).tolist()


def _add_vessel(spec: mujoco.MjSpec, vessel: Vessel, friction: float) -> None:
    c, a = vessel.frame()
    geom = spec.worldbody.add_geom()
    geom.name = VESSEL_GEOM
    geom.type = mujoco.mjtGeom.mjGEOM_CAPSULE
    geom.size = [vessel.radius, vessel.length / 2, 0.0]
    geom.pos = c.tolist()
    geom.quat = _capsule_quat(a)
    geom.rgba = [0.62, 0.12, 0.16, 1.0]
    geom.friction = [friction, 0.005, 0.0001]
    geom.contype = 1
    geom.conaffinity = 1


def build_wrapping_scene(
    params: ObjectSpec, config: SceneConfig | None = None, tools: int = 1
) -> BuiltScene:
    """The scene builder for `WorldConfig.scene_builder`: vessel + flat sheet + PSM tool(s) +
    camera (`tools` 2 for `WorldConfig.arms` 2)."""
    cfg = config or SceneConfig()
    return build_scene(
        params,
        cfg,
        mesh=sheet_mesh(params),
        edit_spec=lambda spec: _add_vessel(spec, VESSEL, cfg.sim.friction),
        tools=tools,
    )


VESSEL_RADIUS_RANGE = (0.008, 0.012)
"""Random vessel placements (`sample_vessel`): radius (m), uniform in this range."""
VESSEL_YAW_DEG = 5.0
"""... the axis turned about z by up to this many degrees either way (from along x)."""
VESSEL_SHIFT = (0.003, 0.01)
"""... the centre moved by up to this much (m) along x and along y, uniform; its height keeps
the underside `WRAP_OFFSET` above the sheet's top."""


def sample_vessel(rng: np.random.Generator, length: float = VESSEL.length) -> Vessel:
    """A random vessel placement over the flat sheet: radius, yaw and position drawn uniformly
    within `VESSEL_RADIUS_RANGE`, `VESSEL_YAW_DEG` and `VESSEL_SHIFT`."""
    r = float(rng.uniform(*VESSEL_RADIUS_RANGE))
    yaw = math.radians(float(rng.uniform(-VESSEL_YAW_DEG, VESSEL_YAW_DEG)))
    x = float(rng.uniform(-VESSEL_SHIFT[0], VESSEL_SHIFT[0]))
    y = float(rng.uniform(-VESSEL_SHIFT[1], VESSEL_SHIFT[1]))
    z = SHEET_DIMS["thickness"] + WRAP_OFFSET + r
    return Vessel(
        center=(x, y, z), axis=(math.cos(yaw), math.sin(yaw), 0.0), radius=r, length=length
    )


def place_vessel(world, vessel: Vessel) -> None:  # world: SimWorld (not imported: no cycle)
    """Move and resize the world's vessel to `vessel` (a static geom: its pose, size and
    collision bounds are set in the model, then the kinematics are recomputed). The sheet must
    be clear of it, as it is lying flat under any `sample_vessel` placement."""
    m, d = world._require()
    gid = vessel_geom_id(m)
    c, a = vessel.frame()
    half = vessel.length / 2
    m.geom_pos[gid] = c
    m.geom_quat[gid] = _capsule_quat(a)
    m.geom_size[gid, :2] = [vessel.radius, half]
    m.geom_rbound[gid] = vessel.radius + half
    m.geom_aabb[gid] = [0.0, 0.0, 0.0, vessel.radius, vessel.radius, vessel.radius + half]
    mujoco.mj_forward(m, d)


CAMERA_TABLE_MARGIN = 0.001
"""The scene's camera keeps points more than 1 mm above the table (the default 5 mm would drop
the whole 3 mm sheet while it lies flat)."""


def wrapping_world_config(**overrides: Any) -> WorldConfig:
    """A WorldConfig that builds the wrapping scene (other settings as given, else defaults;
    without a `scene` override the camera's `table_margin` is `CAMERA_TABLE_MARGIN`)."""
    if "scene" not in overrides:
        overrides["scene"] = SceneConfig(camera=CameraConfig(table_margin=CAMERA_TABLE_MARGIN))
    return WorldConfig(scene_builder=SCENE_BUILDER, **overrides)


# ----------------------------------------------------------------------------------------------
# The vessel and the sheet in a running world
# ----------------------------------------------------------------------------------------------


def vessel_geom_id(model: mujoco.MjModel) -> int:
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, VESSEL_GEOM)
    if gid < 0:
        raise ValueError("this world has no vessel: build it with the wrapping scene builder")
    return int(gid)


def world_vessel(world) -> Vessel:  # world: SimWorld (not imported: no cycle)
    """The vessel as the world's model has it: centre, axis (the capsule's z), radius, length."""
    m, d = world._require()
    gid = vessel_geom_id(m)
    mujoco.mj_kinematics(m, d)
    rot = d.geom_xmat[gid].reshape(3, 3)
    return Vessel(
        center=tuple(float(x) for x in d.geom_xpos[gid]),
        axis=tuple(float(x) for x in rot[:, 2]),
        radius=float(m.geom_size[gid, 0]),
        length=float(2.0 * m.geom_size[gid, 1]),
    )


def vessel_axis(world) -> tuple[np.ndarray, np.ndarray]:
    """The vessel's axis in the world: (centre, unit direction)."""
    return world_vessel(world).frame()


def vessel_radius(world) -> float:
    """The vessel's radius (m)."""
    return world_vessel(world).radius


def free_edge_vertices(world) -> np.ndarray:
    """Mesh indices of the free edge's top vertices (the -y end's upper row), sorted by x."""
    rest = world.scene.mesh.vertices
    surf = np.asarray(world.scene.surface, dtype=np.int64)
    y, z = rest[surf, 1], rest[surf, 2]
    edge = surf[(y < y.min() + 1e-6) & (z > z.max() - 1e-6)]
    return edge[np.argsort(rest[edge, 0])]


def free_edge_points(world, count: int = 2, inset: float = 0.01) -> np.ndarray:
    """`count` grasp points (count x 3, current positions) on the free edge's top row, spread
    evenly along it from `inset` (m) inside one corner to `inset` inside the other."""
    edge = free_edge_vertices(world)
    pos = world.vertex_positions()[edge]
    x0, x1 = pos[:, 0].min() + inset, pos[:, 0].max() - inset
    xs = np.linspace(x0, x1, count) if count > 1 else np.array([0.5 * (x0 + x1)])
    return np.array([pos[np.argmin(np.abs(pos[:, 0] - x))] for x in xs])


def tissue_triangles(world) -> tuple[np.ndarray, np.ndarray]:
    """The tissue's current surface mesh: all vertex positions (from the world) and the
    surface triangles (from the scene's tet mesh, wound outward)."""
    return world.vertex_positions(), world.scene.mesh.boundary_faces()


# ----------------------------------------------------------------------------------------------
# The goal inferred from the vessel
# ----------------------------------------------------------------------------------------------


def cross_section(axis: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit u (towards the free part, perpendicular to the axis) and w (up, perpendicular to
    both) spanning the vessel's cross-section plane."""
    u = direction - (direction @ axis) * axis
    u = u / np.linalg.norm(u)
    w = np.cross(u, axis)
    if w[2] < 0:
        w = -w
    return u, w


def wrap_goal(
    vessel: Vessel,
    cloud: np.ndarray,
    offset: float = WRAP_OFFSET,
    max_angle: float = MAX_WRAP_ANGLE,
    direction: np.ndarray | None = None,
) -> np.ndarray:
    """The goal cloud: the flat sheet's `cloud` (N x 3, as at reset) wrapped over the vessel.

    With the axis a, the horizontal direction u from the axis to the free part (`direction`,
    default: the side where the cloud reaches farthest from the axis) and w = up in the
    cross-section plane, each point p has an along-axis coordinate x = (p - c).a, a coordinate
    s = (p - c).u across it (s = 0 straight below the axis) and a depth d below the cloud's top.
    Points with s <= 0 (between the hinge and the vessel) stay where they are. The rest is
    rolled onto the cylinder of radius R = r + offset (+ d) about the axis, starting straight
    below it and turning towards u, then up, over the top and down the far side: at angle
    t = s / R_mid (R_mid = r + offset + half the cloud's depth range, the sheet's middle layer,
    so that layer keeps its arclength), the point goes to c + x a + R (sin t u - cos t w).
    Beyond `max_angle` the sheet goes on along the tangent, still keeping arclength. A camera
    cloud of the sheet's top face (depth 0 everywhere) lands exactly `offset` off the vessel.
    """
    pts = np.asarray(cloud, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"cloud: expected an (N, 3) array of points, got shape {pts.shape}")
    c, a = vessel.frame()
    rel = pts - c
    if direction is None:
        u0, _ = cross_section(a, np.cross(a, [0.0, 0.0, 1.0]))
        across = rel @ u0
        direction = u0 * np.sign(across[np.argmax(np.abs(across))])
    u, w = cross_section(a, np.asarray(direction, dtype=np.float64))
    x = rel @ a
    s = rel @ u
    depth = pts[:, 2].max() - pts[:, 2]
    r_in = vessel.radius + offset
    r_mid = r_in + 0.5 * float(depth.max())
    rho = r_in + depth
    t = np.minimum(s / r_mid, max_angle)
    beyond = np.clip(s - r_mid * max_angle, 0.0, None)
    radial = np.sin(t)[:, None] * u - np.cos(t)[:, None] * w
    tangent = np.cos(t)[:, None] * u + np.sin(t)[:, None] * w
    wrapped = c + x[:, None] * a + rho[:, None] * radial + beyond[:, None] * tangent
    return np.where((s > 0)[:, None], wrapped, pts)


# ----------------------------------------------------------------------------------------------
# Coverage of the vessel
# ----------------------------------------------------------------------------------------------


def vessel_samples(
    vessel: Vessel,
    band: tuple[float, float] | None = None,
    facing: np.ndarray | None = None,
    arc_deg: float = 180.0,
    around: int = 48,
    along: int = 12,
) -> tuple[np.ndarray, np.ndarray]:
    """Points on the vessel's cylinder and their outward normals ((around * along) x 3 each).

    `around` angles evenly over the arc of `arc_deg` degrees centred on `facing` (projected
    onto the cross-section plane; default straight up, so the default is the upper half; 360
    for all around), times `along` positions evenly over `band` (m along the axis from the
    centre; default the whole straight part).
    """
    c, a = vessel.frame()
    f = np.array([0.0, 0.0, 1.0]) if facing is None else np.asarray(facing, dtype=np.float64)
    f = f - (f @ a) * a
    if np.linalg.norm(f) < 1e-9:
        raise ValueError("facing: must not be parallel to the vessel's axis")
    f = f / np.linalg.norm(f)
    g = np.cross(a, f)
    half = math.radians(arc_deg) / 2
    if arc_deg >= 360.0:
        ang = np.linspace(-math.pi, math.pi, around, endpoint=False)
    else:
        ang = np.linspace(-half, half, around)
    lo, hi = band if band is not None else (-vessel.length / 2, vessel.length / 2)
    xs = np.linspace(lo, hi, along)
    normals = np.cos(ang)[:, None] * f + np.sin(ang)[:, None] * g
    n = np.repeat(normals[None], len(xs), axis=0).reshape(-1, 3)
    axial = np.repeat(xs, len(ang))[:, None] * a
    return c + axial + vessel.radius * n, n


def coverage(
    vessel: Vessel,
    vertices: np.ndarray,
    faces: np.ndarray,
    max_distance: float = COVERAGE_DISTANCE,
    band: tuple[float, float] | None = COVERAGE_BAND,
    facing: np.ndarray | None = None,
    arc_deg: float = 180.0,
    around: int = 48,
    along: int = 12,
) -> float:
    """Fraction of the vessel's sampled surface (`vessel_samples`) covered by the tissue mesh.

    From each sample a ray goes outward along the surface normal (open3d's RaycastingScene on
    the tissue's triangles); the sample is covered if the ray meets the tissue within
    `max_distance`. 0: bare, 1: fully covered.
    """
    import open3d as o3d

    verts = np.asarray(vertices, dtype=np.float64)
    tris = np.asarray(faces, dtype=np.uint32)
    if verts.ndim != 2 or verts.shape[1] != 3 or tris.ndim != 2 or tris.shape[1] != 3:
        raise ValueError(
            f"coverage: expected (N, 3) vertices and (M, 3) faces, got {verts.shape}, {tris.shape}"
        )
    pts, normals = vessel_samples(vessel, band, facing, arc_deg, around, along)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris))
    rays = np.concatenate([pts + 1e-5 * normals, normals], axis=1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return float(np.mean(np.isfinite(t) & (t <= max_distance)))


def camera_facing(world) -> np.ndarray:
    """Unit direction from the vessel's centre to the world's camera (pass it as `facing` to
    measure the arc the camera sees instead of the upper half)."""
    _, d = world._require()
    c, _ = vessel_axis(world)
    v = d.cam_xpos[world.scene.camera_id] - c
    return v / np.linalg.norm(v)


def wrap_coverage(world, **kwargs: Any) -> float:
    """`coverage` of the world's vessel by the tissue's current surface mesh (options as in
    `coverage`: by default the upper half over `COVERAGE_BAND`, rays up to 1 cm)."""
    verts, faces = tissue_triangles(world)
    return coverage(world_vessel(world), verts, faces, **kwargs)


def wrap_succeeded(world, **kwargs: Any) -> bool:
    """Coverage at least `COVERAGE_SUCCESS` (95 %)."""
    return wrap_coverage(world, **kwargs) >= COVERAGE_SUCCESS


def vessel_contacts(world) -> int:
    """Number of active contacts between the tissue flex and the vessel geom."""
    m, d = world._require()
    gid = vessel_geom_id(m)
    return int(sum(1 for i in range(d.ncon) if gid in (d.contact[i].geom[0], d.contact[i].geom[1])))


__all__ = [
    "COVERAGE_BAND",
    "COVERAGE_SUCCESS",
    "SCENE_BUILDER",
    "SHEET_DIMS",
    "VESSEL",
    "Vessel",
    "build_wrapping_scene",
    "camera_facing",
    "coverage",
    "free_edge_points",
    "free_edge_vertices",
    "sheet_mesh",
    "sheet_params",
    "tissue_triangles",
    "vessel_axis",
    "vessel_contacts",
    "vessel_radius",
    "vessel_samples",
    "world_vessel",
    "wrap_coverage",
    "wrap_goal",
    "wrap_succeeded",
    "wrapping_world_config",
]
