"""Object meshes from files: surface meshes (OBJ, STL, PLY, OFF) through trimesh and TetGen,
tetrahedral meshes (.msh, .vtu, .vtk) through meshio, checked so that a bad file fails with one
line naming it; placement on the table (long axis along +y) or by an explicit pose.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from deformernet.geometry.mesh import MeshError, check_tet_mesh, orient_tets, tetrahedralize

SURFACE_SUFFIXES = (".obj", ".stl", ".ply", ".off")
TET_SUFFIXES = (".msh", ".vtu", ".vtk")
MESH_SUFFIXES = SURFACE_SUFFIXES + TET_SUFFIXES
MIN_SIZE_M, MAX_SIZE_M = 0.01, 1.0
"""Allowed largest extent of an object (m): outside it the units are probably wrong."""
SURFACE_VERTEX_RANGE = (4, 200_000)
TET_VERTEX_RANGE = (20, 20_000)
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def is_mesh_path(text: str | Path) -> bool:
    """True when `text` names a mesh file by its suffix (it need not exist yet)."""
    return Path(str(text)).suffix.lower() in MESH_SUFFIXES


def parse_scale(units: str | float | None) -> float:
    """A length factor from 'm', 'cm', 'mm' or a positive number (None = metres)."""
    if units is None:
        return 1.0
    if isinstance(units, str) and units.strip().lower() in UNITS:
        return UNITS[units.strip().lower()]
    try:
        s = float(units)
    except (TypeError, ValueError):
        raise MeshError(
            f"mesh units: {units!r} is neither m, cm, mm nor a positive scale factor"
        ) from None
    if not (math.isfinite(s) and s > 0):
        raise MeshError(f"mesh units: scale factor must be positive, got {units!r}")
    return s


def _existing(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise MeshError(f"{p}: no such mesh file")
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(f"{p}: unknown mesh format {p.suffix!r}; use {', '.join(MESH_SUFFIXES)}")
    return p


def check_size(vertices: np.ndarray, source: str) -> None:
    """Largest extent within 1 cm - 1 m, else the units are probably wrong (say which)."""
    ext = float(np.ptp(vertices, axis=0).max()) if len(vertices) else 0.0
    if ext < MIN_SIZE_M or ext > MAX_SIZE_M:
        hint = ""
        for name, s in (("mm", 0.001), ("cm", 0.01)):
            if MIN_SIZE_M <= ext * s <= MAX_SIZE_M:
                hint = f"; if the file is in {name}, pass --mesh-units {name}"
                break
        raise MeshError(
            f"{source}: object is {ext:.4g} m across, outside 0.01-1 m (probably wrong units{hint})"
        )


def _check_count(n: int, limits: tuple[int, int], source: str, what: str) -> None:
    lo, hi = limits
    if n < lo:
        raise MeshError(f"{source}: {what} has only {n} vertices (at least {lo} needed)")
    if n > hi:
        raise MeshError(f"{source}: {what} has {n} vertices, more than {hi}; decimate it first")


def _check_finite(vertices: np.ndarray, source: str) -> None:
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise MeshError(
            f"{source}: {int(bad.sum())} of {len(vertices)} vertices are NaN or infinite (first: "
            f"vertex {int(np.argmax(bad))}); a corrupt or mis-exported file"
        )


def check_surface(vertices: np.ndarray, faces: np.ndarray, source: str) -> None:
    """Closed (watertight), consistently wound and not self-intersecting."""
    import open3d as o3d
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if not mesh.is_watertight:
        raise MeshError(
            f"{source}: surface is not watertight (holes or non-manifold edges); close it "
            "(e.g. in MeshLab/Blender) before meshing"
        )
    o3 = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(faces, dtype=np.int32)),
    )
    if o3.is_self_intersecting():
        raise MeshError(f"{source}: surface is self-intersecting; repair it before meshing")


MAX_FILLED_FRACTION = 0.02
"""A surface whose holes would cover more than this share of its area is refused, not filled:
the filled patch would be flat and the object's shape a guess."""


def repair_surface(mesh: Any, source: str) -> str:
    """Repair an open or inconsistently wound trimesh in place and say what was done in one line
    on stderr (and return it): duplicate vertices merged, degenerate faces dropped, holes filled,
    winding made consistent. Holes covering more than MAX_FILLED_FRACTION of the surface are
    refused with a MeshError naming the file."""
    import trimesh

    n_vertices = len(mesh.vertices)
    mesh.merge_vertices()
    merged = n_vertices - len(mesh.vertices)
    n_faces = len(mesh.faces)
    mesh.update_faces(mesh.nondegenerate_faces())
    dropped = n_faces - len(mesh.faces)
    mesh.remove_unreferenced_vertices()
    area, n_faces = float(mesh.area), len(mesh.faces)
    trimesh.repair.fill_holes(mesh)
    added = len(mesh.faces) - n_faces
    filled = (float(mesh.area) - area) / max(float(mesh.area), 1e-30)
    if filled > MAX_FILLED_FRACTION:
        raise MeshError(
            f"{source}: its holes cover {100 * filled:.1f} % of the surface (more than "
            f"{100 * MAX_FILLED_FRACTION:g} % is not filled automatically); close them in a mesh "
            "editor (e.g. MeshLab or Blender) first"
        )
    if not mesh.is_watertight:
        open_edges = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
        raise MeshError(
            f"{source}: has holes too large to fill automatically ({open_edges} open edges "
            "remain); close them in a mesh editor (e.g. MeshLab or Blender) first"
        )
    trimesh.repair.fix_winding(mesh)
    line = (
        f"{source}: repaired: {merged} duplicate vertices merged, {dropped} degenerate faces "
        f"dropped, {added} faces added to fill holes ({100 * filled:.2f} % of the surface), "
        "winding made consistent"
    )
    print(line, file=sys.stderr)
    return line


def load_surface(path: str | Path, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (m) and outward-wound triangles of a closed surface mesh file.

    A mesh that is already closed is kept as stored (vertex order included); otherwise it is
    repaired (`repair_surface`: one line says what was done; large holes are refused) and must
    then be watertight.
    """
    import trimesh

    p = _existing(path)
    if p.suffix.lower() not in SURFACE_SUFFIXES:
        raise MeshError(f"{p}: a tetrahedral mesh, not a surface; load it with load_tet_mesh")
    try:
        mesh = trimesh.load(p, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on malformed files
        raise MeshError(f"{p}: cannot be read as a surface mesh ({exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshError(f"{p}: holds no triangles")
    _check_count(len(mesh.vertices), SURFACE_VERTEX_RANGE, str(p), "surface")
    if not mesh.is_watertight or not mesh.is_winding_consistent:
        repair_surface(mesh, str(p))
    v = np.asarray(mesh.vertices, dtype=np.float64) * float(scale)
    f = np.asarray(mesh.faces, dtype=np.int64)
    _check_finite(v, str(p))
    check_surface(v, f, str(p))
    check_size(v, str(p))
    if trimesh.Trimesh(v, f, process=False).volume < 0:
        f = f[:, ::-1].copy()
    return v, f


def load_tet_mesh(path: str | Path, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (m) and positively oriented tets of a .msh/.vtu/.vtk file; refuses inverted or
    degenerate elements."""
    import meshio

    p = _existing(path)
    if p.suffix.lower() not in TET_SUFFIXES:
        raise MeshError(f"{p}: a surface mesh, not a tetrahedral one; load it with load_surface")
    try:
        m = meshio.read(p)
    except Exception as exc:  # meshio raises many types on malformed files
        raise MeshError(f"{p}: cannot be read as a tetrahedral mesh ({exc})") from exc
    tets = [np.asarray(c.data, dtype=np.int64) for c in m.cells if c.type == "tetra"]
    if not tets:
        kinds = sorted({c.type for c in m.cells})
        raise MeshError(f"{p}: holds no linear tetrahedra (cell types {kinds})")
    t = np.concatenate(tets)
    v = np.asarray(m.points, dtype=np.float64)[:, :3] * float(scale)
    used = np.unique(t)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    v, t = v[used], remap[t]
    _check_finite(v, str(p))
    _check_count(len(v), TET_VERTEX_RANGE, str(p), "tetrahedral mesh")
    check_size(v, str(p))
    check_tet_mesh(v, t, str(p))
    return v, t


def mesh_surface_file(
    path: str | Path, target_vertices: int, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Load a surface file and tet-mesh it with TetGen to about `target_vertices` vertices.

    Surfaces much finer than the target are decimated first (open3d quadric decimation).
    """
    v, f = load_surface(path, scale)
    budget = max(int(0.6 * target_vertices), 40)
    if len(v) > budget:
        import open3d as o3d

        o3 = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32))
        )
        o3 = o3.simplify_quadric_decimation(target_number_of_triangles=2 * budget)
        o3.remove_degenerate_triangles()
        o3.remove_unreferenced_vertices()
        v2, f2 = np.asarray(o3.vertices), np.asarray(o3.triangles, dtype=np.int64)
        try:
            check_surface(v2, f2, str(path))
            v, f = v2, f2
        except MeshError:
            pass  # decimation broke the surface: mesh the original (more vertices, but valid)
    try:
        nodes, elems = tetrahedralize(v, f, target_vertices)
    except RuntimeError as exc:
        raise MeshError(
            f"{path}: TetGen failed ({exc}); is the surface self-intersecting?"
        ) from exc
    lo = TET_VERTEX_RANGE[0]
    if len(nodes) < lo:
        raise MeshError(
            f"{path}: TetGen made only {len(nodes)} vertices from its {len(v)}-vertex surface, "
            f"at least {lo} are needed to simulate it; subdivide the surface (more triangles)"
        )
    tets = orient_tets(nodes, elems)
    check_tet_mesh(nodes, tets, str(path))
    return nodes, tets


def load_object_mesh(
    path: str | Path, target_vertices: int = 500, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and tets of any supported file: surface files are tet-meshed, tet files kept."""
    p = _existing(path)
    if p.suffix.lower() in TET_SUFFIXES:
        return load_tet_mesh(p, scale)
    return mesh_surface_file(p, target_vertices, scale)


# -- placement ---------------------------------------------------------------------------------


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def parse_placement(text: str | None) -> tuple[str, np.ndarray | None]:
    """'table' (default), 'as-is', or 'x y z qw qx qy qz' (a pose applied to file coordinates)."""
    if text is None or str(text).strip() in ("", "table"):
        return "table", None
    t = str(text).strip()
    if t == "as-is":
        return "as-is", None
    try:
        vals = np.array([float(s) for s in t.replace(",", " ").split()])
    except ValueError:
        vals = np.zeros(0)
    if vals.shape != (7,) or not np.isfinite(vals).all() or np.linalg.norm(vals[3:]) < 1e-9:
        raise MeshError(
            f"placement: expected 'table', 'as-is' or 'x y z qw qx qy qz', got {text!r}"
        )
    return "pose", vals


def place_vertices(vertices: np.ndarray, placement: str | None) -> np.ndarray:
    """Object-frame vertices: resting on the table (z >= 0) with the longest extent along y and
    the shortest along z, centred in x and y ('table'); unchanged ('as-is'); or posed."""
    kind, pose = parse_placement(placement)
    v = np.asarray(vertices, dtype=np.float64)
    if kind == "as-is":
        return v.copy()
    if kind == "pose":
        return v @ quat_to_matrix(pose[3:]).T + pose[:3]
    ext = np.ptp(v, axis=0)
    order = np.argsort(ext, kind="stable")  # shortest, middle, longest
    perm = np.array([order[1], order[2], order[0]])  # -> x middle, y longest, z shortest
    rot = np.zeros((3, 3))
    rot[np.arange(3), perm] = 1.0
    if np.linalg.det(rot) < 0:
        rot[0] *= -1.0  # a proper rotation: mirror x back
    out = v @ rot.T
    lo, hi = out.min(axis=0), out.max(axis=0)
    out -= np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    return out
