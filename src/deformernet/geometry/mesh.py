"""Tetrahedral meshes: the TetMesh type, TetGen meshing, ring-built closed surfaces, quality.

Nothing here needs the simulator: the object families (`sim.objects`) and the mesh-file loader
(`geometry.mesh_io`) build on these helpers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


class MeshError(ValueError):
    """A mesh that cannot be simulated; the message is one line naming the source and the fix."""


@dataclass
class TetMesh:
    """A tetrahedral mesh: vertices (N, 3) in metres, tets (M, 4) positively oriented."""

    vertices: np.ndarray
    tets: np.ndarray
    fixed: np.ndarray
    """Indices of the vertices pinned to the table (the fixed side)."""

    def volumes(self) -> np.ndarray:
        return tet_volumes(self.vertices, self.tets)

    def lumped_masses(self, density: float) -> np.ndarray:
        """Each tet's mass split equally among its four vertices."""
        m = np.zeros(len(self.vertices))
        np.add.at(m, self.tets.ravel(), np.repeat(density * self.volumes() / 4.0, 4))
        return m

    def boundary_faces(self) -> np.ndarray:
        """Triangles on the surface, wound so that their normals point out of the solid."""
        t = self.tets
        faces = np.concatenate([t[:, [1, 2, 3]], t[:, [0, 3, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 1]]])
        key = np.sort(faces, axis=1)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        return faces[counts[inv.ravel()] == 1]

    def vertex_normals(self, positions: np.ndarray | None = None) -> np.ndarray:
        """Area-weighted outward normals of the surface vertices (zero inside), optionally for
        deformed `positions` of the same mesh."""
        v = self.vertices if positions is None else np.asarray(positions, dtype=np.float64)
        f = self.boundary_faces()
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        normals = np.zeros_like(v)
        for k in range(3):
            np.add.at(normals, f[:, k], n)
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        return np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)

    def surface_vertices(self) -> np.ndarray:
        return np.unique(self.boundary_faces())

    def quality(self) -> TetQuality:
        return tet_quality(self.vertices, self.tets)


def tet_volumes(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes; positive for the orientation TetMesh uses."""
    a, b, c, d = (vertices[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


@dataclass(frozen=True)
class TetQuality:
    """Element quality of a tet mesh."""

    n_tets: int
    n_inverted: int
    """Tets with negative signed volume."""
    n_degenerate: int
    """Tets whose volume is below 1e-6 of the mean (flat slivers the solver cannot invert)."""
    min_dihedral_deg: float
    """Smallest dihedral angle over all tets (degrees); a regular tet has 70.5."""
    max_dihedral_deg: float


def dihedral_angles(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M, 6) interior dihedral angles (degrees) at the six edges of every tet."""
    p = [vertices[tets[:, i]] for i in range(4)]
    # Outward-or-inward face normals opposite each vertex; the angle at edge (i, j) is
    # pi minus the angle between the normals of the two faces that share it.
    faces = {0: (1, 2, 3), 1: (0, 2, 3), 2: (0, 1, 3), 3: (0, 1, 2)}
    normals = {}
    for k, (a, b, c) in faces.items():
        n = np.cross(p[b] - p[a], p[c] - p[a])
        inward = np.einsum("ij,ij->i", n, p[k] - p[a]) > 0
        n[inward] *= -1.0  # outward
        normals[k] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    out = []
    for i in range(4):
        for j in range(i + 1, 4):
            # The edge (i, j) is shared by the faces opposite the two other vertices.
            k, m = (x for x in range(4) if x not in (i, j))
            cos = np.clip(np.einsum("ij,ij->i", normals[k], normals[m]), -1.0, 1.0)
            out.append(180.0 - np.degrees(np.arccos(cos)))
    return np.stack(out, axis=1)


def tet_quality(vertices: np.ndarray, tets: np.ndarray) -> TetQuality:
    vertices = np.asarray(vertices, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    vol = tet_volumes(vertices, tets)
    mean = float(np.abs(vol).mean()) if len(vol) else 0.0
    ang = dihedral_angles(vertices, tets) if len(tets) else np.zeros((0, 6))
    return TetQuality(
        n_tets=int(len(tets)),
        n_inverted=int((vol < 0).sum()),
        n_degenerate=int((np.abs(vol) <= 1e-6 * mean).sum()) if mean > 0 else int(len(tets)),
        min_dihedral_deg=float(ang.min()) if ang.size else 0.0,
        max_dihedral_deg=float(ang.max()) if ang.size else 0.0,
    )


def check_tet_mesh(
    vertices: np.ndarray, tets: np.ndarray, source: str, min_dihedral_deg: float = 0.1
) -> TetQuality:
    """Refuse inverted, degenerate or needle-thin tetrahedra with one line naming `source`."""
    q = tet_quality(vertices, tets)
    if q.n_tets == 0:
        raise MeshError(f"{source}: holds no tetrahedra")
    if q.n_inverted:
        raise MeshError(
            f"{source}: {q.n_inverted} of {q.n_tets} tetrahedra are inverted (negative volume); "
            "re-export the mesh with consistent element orientation"
        )
    if q.n_degenerate or q.min_dihedral_deg < min_dihedral_deg:
        raise MeshError(
            f"{source}: degenerate tetrahedra ({q.n_degenerate} of {q.n_tets} flat, smallest "
            f"dihedral angle {q.min_dihedral_deg:.2f} deg < {min_dihedral_deg}); remesh it"
        )
    return q


def orient_tets(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Flip negatively oriented tets and drop (near-)zero-volume ones."""
    tets = np.asarray(tets, dtype=np.int64).copy()
    a, b, c, d = (vertices[tets[:, i]] for i in range(4))
    vol = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)
    flip = vol < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    return tets[np.abs(vol) > 1e-15]


def grid_counts(sizes: tuple[float, ...], target: int) -> list[int]:
    """Vertices per axis so that the product is close to `target` with near-cubic cells."""
    best = None
    vol = float(np.prod(sizes))
    for scale in np.linspace(0.5, 2.0, 61):
        h = (vol / target) ** (1 / 3) * scale
        counts = [max(2, int(round(s / h)) + 1) for s in sizes]
        err = abs(np.prod(counts) - target)
        if best is None or err < best[0]:
            best = (err, counts)
    return best[1]


def tetrahedralize(
    vertices: np.ndarray, faces: np.ndarray, target: int
) -> tuple[np.ndarray, np.ndarray]:
    """TetGen quality mesh of a closed surface with about `target` vertices (a few tries)."""
    import tetgen
    import trimesh

    volume = float(trimesh.Trimesh(vertices, faces, process=False).volume)
    maxvol = volume / max(target, 10) * 2.0
    best = None
    for _ in range(6):
        tg = tetgen.TetGen(vertices, faces)
        nodes, elems, *_ = tg.tetrahedralize(order=1, minratio=1.5, maxvolume=maxvol, quality=True)
        err = abs(len(nodes) - target) / target
        if best is None or err < best[0]:
            best = (err, nodes, elems)
        if err < 0.1:
            break
        maxvol *= (len(nodes) / target) ** 1.2
    return np.asarray(best[1], dtype=np.float64), np.asarray(best[2], dtype=np.int64)


def ring(radius: float, z: float, spacing: float, minimum: int = 6) -> np.ndarray:
    """A ring of points starting at angle 0 (the stitching relies on that order)."""
    n = max(minimum, int(round(2 * math.pi * radius / spacing)))
    ph = 2 * math.pi * np.arange(n) / n
    return np.stack([radius * np.cos(ph), radius * np.sin(ph), np.full(n, z)], axis=1)


class RingSurfaceBuilder:
    """Closed surfaces made of coaxial rings (about z), stitched band by band."""

    def __init__(self) -> None:
        self.verts: list[np.ndarray] = []
        self.faces: list[tuple[int, int, int]] = []
        self.prev: list[int] | None = None

    def add(self, points: np.ndarray) -> None:
        start = len(self.verts)
        self.verts.extend(np.atleast_2d(points))
        idx = list(range(start, len(self.verts)))
        if self.prev is not None:
            self.faces += stitch_rings(self.prev, idx, self.verts)
        self.prev = idx

    def disk(self, radius: float, z: float, spacing: float, inward: bool) -> None:
        """Concentric rings from the rim to the centre (inward) or from the centre out."""
        n = max(1, int(round(radius / spacing)))
        radii = [radius * i / n for i in range(n + 1)]
        for r in radii[::-1] if inward else radii:
            self.add(np.array([[0.0, 0.0, z]]) if r == 0 else ring(r, z, spacing))

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        v = np.array(self.verts)
        return v, orient_outward(v, np.array(self.faces, dtype=np.int64))


def stitch_rings(a: list[int], b: list[int], verts: list[np.ndarray]) -> list[tuple[int, int, int]]:
    """Triangulate the band between two closed rings (either may be a single point)."""
    if len(a) == 1:
        return [(a[0], b[j], b[(j + 1) % len(b)]) for j in range(len(b))]
    if len(b) == 1:
        return [(a[(j + 1) % len(a)], a[j], b[0]) for j in range(len(a))]
    ang = lambda idx: math.atan2(verts[idx][1], verts[idx][0]) % (2 * math.pi)  # noqa: E731
    ia = ib = 0
    faces = []
    na, nb = len(a), len(b)
    while ia < na or ib < nb:
        ta = ang(a[(ia + 1) % na]) if ia + 1 < na else 2 * math.pi
        tb = ang(b[(ib + 1) % nb]) if ib + 1 < nb else 2 * math.pi
        if ia < na and (ib >= nb or ta <= tb):
            faces.append((a[ia % na], a[(ia + 1) % na], b[ib % nb]))
            ia += 1
        else:
            faces.append((a[ia % na], b[(ib + 1) % nb], b[ib % nb]))
            ib += 1
    return faces


def orient_outward(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Orient every face away from the solid's centroid (valid for star-shaped solids)."""
    c = v.mean(axis=0)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = np.einsum("ij,ij->i", n, v[f].mean(axis=1) - c) < 0
    f = f.copy()
    f[flip] = f[flip][:, ::-1]
    return f


def mesh_to_target(
    surface: Callable[[float], tuple[np.ndarray, np.ndarray]], target: int, spacing0: float
) -> tuple[np.ndarray, np.ndarray]:
    """Re-space the surface until tetgen's vertex count is near `target` (a few cheap tries)."""
    spacing = spacing0
    best = None
    for _ in range(5):
        nodes, elems = tetrahedralize(*surface(spacing), target)
        err = abs(len(nodes) - target) / target
        if best is None or err < best[0]:
            best = (err, nodes, elems)
        if err < 0.12:
            break
        spacing *= (len(nodes) / target) ** 0.45
    return best[1], best[2]


def uv_sphere(spacing: float, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Closed unit-sphere surface of rings about z, spaced about `spacing` (relative)."""
    n = max(4, int(round(math.pi * radius / spacing)))
    sb = RingSurfaceBuilder()
    sb.add(np.array([[0.0, 0.0, -radius]]))
    for i in range(1, n):
        th = math.pi * i / n
        sb.add(ring(radius * math.sin(th), -radius * math.cos(th), spacing, minimum=8))
    sb.add(np.array([[0.0, 0.0, radius]]))
    return sb.result()
