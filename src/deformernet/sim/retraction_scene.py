"""The surgical-retraction scene: a thin tissue layer draped over a rigid kidney (docs/design.md 6).

Layout, in the world frame of the other scenes (table z = 0, PSM remote centre of motion at
(0, 0.05, 0.20), the standard camera):

- **Kidney**: a rigid, static mesh geom made by `kidney_mesh` (an ellipsoid bent into a bean,
  with a hilum dent and one pole slightly larger), shipped as `assets/kidney.obj`. Its long axis
  runs along x, centred at `KIDNEY_POSITION`; the lower part is hidden below the table top. MuJoCo
  collides mesh geoms by their convex hull, so the hilum dent is filled for contact.
- **Tissue**: a box flex (`ObjectSpec.family == "box"`, default 0.15 x 0.20 x 0.015 m: width
  along x, length along y, thickness), centred at `TISSUE_CENTER_XY`. Its **fixed edge (the hinge)
  is the +y end face**, towards the PSM; the robot grasps the free part and folds it up and back
  over the hinge (+y and +z), which is also the direction the training offsets dy ~ U(0, m),
  dz ~ U(0, m) move. The rest shape is the flat box sheared vertically onto the kidney (every
  vertex raised by the draped support height, so tet volumes are unchanged): the layer lies on the
  kidney from the start instead of falling onto it.

`WorldConfig(scene_builder=SCENE_BUILDER)` makes `SimWorld` (and so `deformernet generate`) build
this scene for any box `ObjectSpec`; `tissue_params` / `sample_tissue` give the tissue's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from deformernet.geometry.mesh import MeshError, TetMesh
from deformernet.geometry.mesh_io import load_surface
from deformernet.sim.objects import (
    KIDNEY_FILE,
    ObjectSpec,
    box_mesh,
    check_stiffness_class,
    sample_young,
    tissue_spec,
)
from deformernet.sim.scene import BuiltScene, SceneConfig, build_scene
from deformernet.sim.world import WorldConfig

KIDNEY_GEOM = "kidney"
SCENE_BUILDER = "deformernet.sim.retraction_scene:build_retraction_scene"

TISSUE_CENTER_XY = (0.0, 0.02)
"""Centre of the tissue's footprint: free edge at y = -0.08 (inside the PSM's reach at table
height), hinge at y = +0.12."""
KIDNEY_POSITION = (0.0, 0.0, 0.004)
"""Where the kidney's centre (of its bounding box) sits; its top is ~3.2 cm above the table."""
DRAPE_SLOPE = 1.0
"""The rest shape falls from the kidney to the table with at most this slope (dz/dr)."""
DRAPE_CLEARANCE = 0.0015
"""Gap (m) left between the rest shape and the kidney; the layer settles onto it under gravity."""


# ----------------------------------------------------------------------------------------------
# The kidney mesh (ours: generated here, shipped as assets/kidney.obj)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KidneyShape:
    """A deformed ellipsoid that reads as a kidney; sizes of an adult kidney, in metres."""

    semi_axes: tuple[float, float, float] = (0.055, 0.030, 0.028)
    """Half length (x), half width (y), half thickness (z) before deformation."""
    bend: float = 0.35
    """Bean curvature: the poles move towards +y by this fraction of the half width."""
    hilum_depth: float = 0.35
    """Depth of the dent on the +y (concave, medial) side, as a fraction of the half width."""
    hilum_width: float = 0.35
    """Width of the dent along x, as a fraction of the half length."""
    taper: float = 0.08
    """The +x pole is this much fuller than the -x pole (relative thickness change)."""
    subdivisions: int = 3
    """Icosphere subdivisions: 3 gives 642 vertices, 1280 triangles (~40 kB as OBJ)."""


def kidney_mesh(shape: KidneyShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) and outward-wound triangles (M, 3) of the kidney, centred at the origin.

    Deterministic: the shipped `assets/kidney.obj` is this mesh (`write_kidney_obj`).
    """
    import trimesh

    s = shape or KidneyShape()
    sphere = trimesh.creation.icosphere(subdivisions=s.subdivisions, radius=1.0)
    u = np.asarray(sphere.vertices, dtype=np.float64)
    faces = np.asarray(sphere.faces, dtype=np.int64)
    a, b, c = s.semi_axes
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    z = z * (1.0 + s.taper * x)
    dent = s.hilum_depth * np.exp(-((x / s.hilum_width) ** 2)) * np.clip(y, 0.0, None) ** 2
    y = y - dent
    y = y + s.bend * x**2
    verts = np.stack([a * x, b * y, c * z], axis=1)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    verts -= 0.5 * (lo + hi)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if mesh.volume < 0:
        faces = faces[:, ::-1]
    return verts, faces


def write_kidney_obj(path: str | Path = KIDNEY_FILE, shape: KidneyShape | None = None) -> Path:
    """Write the kidney mesh as a Wavefront OBJ (how the shipped asset was made)."""
    verts, faces = kidney_mesh(shape)
    lines = [
        "# kidney for the deformernet retraction scene; made by",
        "# deformernet.sim.retraction_scene.write_kidney_obj() (deformed ellipsoid, metres)",
    ]
    lines += [f"v {v[0]:.6f} {v[1]:.6f} {v[2]:.6f}" for v in verts]
    lines += [f"f {f[0] + 1} {f[1] + 1} {f[2] + 1}" for f in faces]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def load_kidney(path: str | Path = KIDNEY_FILE) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of the kidney surface, read through the mesh-file path
    (`geometry.mesh_io.load_surface`: trimesh, watertight and self-intersection checks)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"kidney mesh {path} is missing; recreate it with "
            "`python -c 'from deformernet.sim.retraction_scene import write_kidney_obj; "
            "write_kidney_obj()'`"
        )
    try:
        return load_surface(path)
    except MeshError as exc:
        raise ValueError(str(exc)) from None


def kidney_world_mesh(path: str | Path = KIDNEY_FILE) -> tuple[np.ndarray, np.ndarray]:
    """The kidney's vertices placed in the world (at `KIDNEY_POSITION`) and its faces."""
    v, f = load_kidney(path)
    return v + np.asarray(KIDNEY_POSITION), f


# ----------------------------------------------------------------------------------------------
# The tissue layer
# ----------------------------------------------------------------------------------------------


def tissue_params(
    young: float = 5000.0, target_vertices: int = 500, dims: dict[str, float] | None = None
) -> ObjectSpec:
    """The retraction tissue as an ObjectSpec: a box flex of tissue density, named 'tissue'."""
    return tissue_spec(young, target_vertices, dims)


def sample_tissue(
    rng: np.random.Generator, stiffness_kpa: int = 5, target_vertices: int = 500
) -> ObjectSpec:
    """A tissue layer with Young's modulus drawn from a stiffness class (inside, within 2 sd)."""
    p = tissue_params(
        sample_young(check_stiffness_class(stiffness_kpa), True, rng), target_vertices
    )
    p.stiffness_kpa = int(stiffness_kpa)
    p.inside = True
    return p


def _support_height(xy: np.ndarray, kidney: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Height of the draped support under each (x, y): the kidney's top, widened by a cone of
    slope `DRAPE_SLOPE` (a sheet hangs from it rather than hugging the sides), at least 0."""
    import open3d as o3d

    verts, faces = kidney
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    step = 0.002
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + step, step), np.arange(lo[1], hi[1] + step, step))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    rays = np.zeros((len(grid), 6), dtype=np.float32)
    rays[:, :2] = grid
    rays[:, 2] = hi[2] + 0.1
    rays[:, 5] = -1.0
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    hit = np.isfinite(t)
    top = np.zeros(len(grid))
    top[hit] = hi[2] + 0.1 - t[hit]
    keep = hit & (top > 0)
    if not keep.any():
        return np.zeros(len(xy))
    g, h = grid[keep], top[keep]
    dist = np.linalg.norm(xy[:, None, :] - g[None, :, :], axis=2)
    return np.maximum(0.0, (h[None, :] - DRAPE_SLOPE * dist).max(axis=1))


def tissue_mesh(params: ObjectSpec, kidney: tuple[np.ndarray, np.ndarray]) -> TetMesh:
    """The box mesh turned so its fixed face is the +y end, centred at `TISSUE_CENTER_XY`, and
    sheared up onto the kidney (z += support height at the vertex's x, y)."""
    if params.family != "box":
        raise ValueError(
            f"retraction scene: the tissue layer is a box flex, got family {params.family!r}"
        )
    d = params.dims
    base = box_mesh(d["width"], d["length"], d["thickness"], params.target_vertices)
    v = base.vertices.copy()
    # A half turn about z keeps the tets' orientation and moves the fixed (-y) face to +y.
    v[:, 0], v[:, 1] = -v[:, 0], -v[:, 1]
    v[:, 0] += TISSUE_CENTER_XY[0]
    v[:, 1] += TISSUE_CENTER_XY[1]
    lift = _support_height(v[:, :2], kidney)
    # The clearance fades out over the last 5 mm of support height, so the sheet meets the
    # table without a step.
    v[:, 2] += lift + DRAPE_CLEARANCE * np.clip(lift / 0.005, 0.0, 1.0)
    return TetMesh(v, base.tets.copy(), base.fixed.copy())


def _add_kidney(spec: mujoco.MjSpec, kidney: tuple[np.ndarray, np.ndarray], friction: float):
    verts, faces = kidney
    mesh = spec.add_mesh()
    mesh.name = KIDNEY_GEOM
    mesh.uservert = verts.astype(np.float64).ravel().tolist()
    mesh.userface = faces.astype(np.int32).ravel().tolist()
    geom = spec.worldbody.add_geom()
    geom.name = KIDNEY_GEOM
    geom.type = mujoco.mjtGeom.mjGEOM_MESH
    geom.meshname = KIDNEY_GEOM
    geom.rgba = [0.55, 0.16, 0.14, 1.0]
    geom.friction = [friction, 0.005, 0.0001]
    geom.contype = 1
    geom.conaffinity = 1


def build_retraction_scene(params: ObjectSpec, config: SceneConfig | None = None) -> BuiltScene:
    """The scene builder for `WorldConfig.scene_builder`: kidney + draped tissue + PSM + camera."""
    cfg = config or SceneConfig()
    kidney = kidney_world_mesh()
    mesh = tissue_mesh(params, kidney)
    return build_scene(
        params, cfg, mesh=mesh, edit_spec=lambda spec: _add_kidney(spec, kidney, cfg.sim.friction)
    )


def retraction_world_config(**overrides: Any) -> WorldConfig:
    """A WorldConfig that builds the retraction scene (other settings as given, else defaults)."""
    return WorldConfig(scene_builder=SCENE_BUILDER, **overrides)


# ----------------------------------------------------------------------------------------------
# Measurements on a running world
# ----------------------------------------------------------------------------------------------


def kidney_geom_id(model: mujoco.MjModel) -> int:
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, KIDNEY_GEOM)
    if gid < 0:
        raise ValueError("this world has no kidney: build it with the retraction scene builder")
    return int(gid)


def kidney_distance(points: np.ndarray, path: str | Path = KIDNEY_FILE) -> np.ndarray:
    """Signed distance (m) of each point to the kidney mesh surface: negative inside."""
    import open3d as o3d

    verts, faces = kidney_world_mesh(path)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    pts = o3d.core.Tensor(np.asarray(points, dtype=np.float32))
    return scene.compute_signed_distance(pts).numpy().astype(np.float64)


def kidney_penetration(points: np.ndarray, path: str | Path = KIDNEY_FILE) -> np.ndarray:
    """Depth (m) of each point inside the kidney mesh (0 outside)."""
    return np.clip(-kidney_distance(points, path), 0.0, None)


def kidney_exposure(world) -> float:  # world: SimWorld (not imported: no cycle)
    """Fraction of the kidney the camera sees uncovered by the tissue.

    Two segmentation renders from the world's camera with the tool hidden: the kidney pixels
    visible now, divided by the kidney pixels visible with the tissue hidden too (the kidney's
    whole camera-facing surface above the table). 0 = fully covered, 1 = fully exposed.
    """
    m, d = world._require()
    world.update_positions()
    gid = kidney_geom_id(m)
    renderer = world.camera.renderer
    cam = world.scene.camera_id
    opt = mujoco.MjvOption()
    tool = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tool")
    saved = m.geom_group.copy()
    try:
        m.geom_group[m.geom_bodyid == tool] = 5  # groups >= 3 are hidden by default
        renderer.enable_segmentation_rendering()
        renderer.update_scene(d, cam, opt)
        seg = renderer.render()
        now = int(((seg[..., 0] == gid) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))).sum())
        opt.flexgroup[:] = 0
        renderer.update_scene(d, cam, opt)
        seg = renderer.render()
        full = int(((seg[..., 0] == gid) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))).sum())
    finally:
        renderer.disable_segmentation_rendering()
        m.geom_group[:] = saved
    return 0.0 if full == 0 else float(now) / float(full)


def pinned_positions(world) -> np.ndarray:
    """World positions of the tissue's pinned (hinge) vertices: they can never move."""
    return world.vertex_positions()[np.asarray(world.scene.mesh.fixed, dtype=np.int64)]


def retraction_grasp_point(world, normal: np.ndarray, d: float, band: float = 0.01) -> np.ndarray:
    """The manipulation point for a plane: where the tissue is farthest behind it.

    Among the graspable surface vertices (`SimWorld.graspable_vertices`: upward-facing, free,
    away from the hinge), those within `band` of the most negative n.x + d; of these, the one
    nearest the line through the tissue's centre along the plane normal (horizontally), so a
    straight plane is retracted from the middle of the free edge and a slanted one from its
    corner. The first such vertex the PSM can reach (tip within 1 mm) is returned.
    """
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    cand = world.graspable_vertices()
    if len(cand) == 0:
        raise RuntimeError("no graspable vertex on the tissue's free part")
    verts = world.vertex_positions()
    pts = verts[cand]
    sd = pts @ n + d
    rel = (pts - tissue_center(world))[:, :2]
    h = n[:2] / (np.linalg.norm(n[:2]) + 1e-12)
    lateral = np.abs(rel @ np.array([-h[1], h[0]]))
    near = sd <= sd.min() + band
    order = np.lexsort((lateral, ~near))  # the band first, nearest the centre line first
    order = np.concatenate([order[near[order]], np.argsort(sd)])
    for k in order[:80]:
        p = pts[k]
        q = world.controller.inverse_kinematics(p, world.q)
        if np.linalg.norm(world.psm.tip_position(q) - p) < 1e-3:
            return p.copy()
    raise RuntimeError("no graspable tissue vertex behind the plane is inside the PSM workspace")


def kidney_contacts(world) -> int:
    """Number of active contacts between the tissue flex and the kidney geom."""
    m, d = world._require()
    gid = kidney_geom_id(m)
    return int(sum(1 for i in range(d.ncon) if gid in (d.contact[i].geom[0], d.contact[i].geom[1])))


def tissue_center(world) -> np.ndarray:
    """Centre (x, y, z) of the tissue's current surface-vertex bounding box."""
    s = world.surface_positions()
    return 0.5 * (s.min(axis=0) + s.max(axis=0))


PLANE_BOX = ((-0.15, -0.15, 0.0), (0.15, 0.2, 0.22))
"""The part of a plane drawn in videos: its intersection with this box (m) around the tissue."""


def plane_overlay(world, normal: np.ndarray, d: float, box: tuple | None = None) -> np.ndarray:
    """The camera's RGB image with the plane n.x + d = 0 drawn in, for videos.

    Pixels where the plane lies in front of the scene (within `box`, default the workspace
    around the tissue) are tinted blue, the plane's cut through the scene is drawn in white, and
    tissue pixels on the wrong side (n.x + d <= 0) are tinted red.
    """
    m, d_ = world._require()
    n = np.asarray(normal, dtype=np.float64)
    rgb = world.render_rgb().astype(np.float64)
    frame = world.camera.capture(d_)
    cam = world.scene.camera_id
    rot = d_.cam_xmat[cam].reshape(3, 3)
    pos = d_.cam_xpos[cam]
    rays = world.camera._rays @ rot.T  # world direction per unit camera depth
    denom = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -(pos @ n + d) / denom
    pts = pos + rays * t[..., None]
    lo, hi = (np.asarray(b, dtype=np.float64) for b in (box or PLANE_BOX))
    inside = np.isfinite(t) & (t > 0) & np.all((pts >= lo) & (pts <= hi), axis=-1)
    scene_depth = np.where(frame.depth > 0, frame.depth, np.inf)
    front = inside & (t < scene_depth)
    cut = inside & (np.abs(t - scene_depth) < 0.004)
    wrong = frame.mask & ((frame.points @ n + d) <= 0)
    rgb[wrong] = 0.45 * rgb[wrong] + 0.55 * np.array([230.0, 30.0, 30.0])
    rgb[front] = 0.7 * rgb[front] + 0.3 * np.array([40.0, 110.0, 255.0])
    rgb[cut] = np.array([255.0, 255.0, 255.0])
    return np.clip(rgb, 0, 255).astype(np.uint8)


__all__ = [
    "KidneyShape",
    "SCENE_BUILDER",
    "build_retraction_scene",
    "kidney_exposure",
    "kidney_mesh",
    "kidney_penetration",
    "kidney_contacts",
    "kidney_distance",
    "load_kidney",
    "pinned_positions",
    "plane_overlay",
    "retraction_grasp_point",
    "retraction_world_config",
    "sample_tissue",
    "tissue_center",
    "tissue_mesh",
    "tissue_params",
    "write_kidney_obj",
]
