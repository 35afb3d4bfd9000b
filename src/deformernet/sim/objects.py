"""Deformable primitives: their size and stiffness distributions and their tetrahedral meshes.

Every object lies on the table (z = 0) with its long axis along +y and its fixed side at the
-y end, so the robot (on the +y side) pulls the free end, as in the original set-up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from deformernet.config import from_dict, to_dict

SHAPES = ("box", "cylinder", "hemisphere")
STIFFNESS_CLASSES_KPA = {1: (1.0, 0.2), 5: (5.0, 1.0), 10: (10.0, 1.0)}
"""Young's modulus classes: mean and standard deviation in kPa (DESIGN.md 6)."""

# Training ("inside") ranges in metres. Box length is U(width, 0.21): its range depends on width.
INSIDE_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "box": {"width": (0.07, 0.14), "length": (0.07, 0.21), "thickness": (0.028, 0.042)},
    "cylinder": {"radius": (0.015, 0.03), "length": (0.115, 0.20)},
    "hemisphere": {"radius": (0.10, 0.15)},
}
# How far outside the training range "outside" objects go, as a factor of the range limit.
OUTSIDE_SPAN = (0.6, 1.45)
REQUIRED_DIMS = {k: tuple(v) for k, v in INSIDE_RANGES.items()}


def check_shape(shape: str) -> str:
    if shape not in SHAPES:
        raise ValueError(f"shape: unknown object type {shape!r}; choose one of {', '.join(SHAPES)}")
    return shape


def check_stiffness_class(kpa: int | float) -> int:
    if kpa not in STIFFNESS_CLASSES_KPA:
        raise ValueError(
            f"stiffness: unknown class {kpa!r} kPa; choose one of {sorted(STIFFNESS_CLASSES_KPA)}"
        )
    return int(kpa)


@dataclass
class ObjectParams:
    """Everything that defines one simulated object; round-trips through JSON."""

    shape: str = "box"
    dims: dict[str, float] = field(
        default_factory=lambda: {"width": 0.10, "length": 0.16, "thickness": 0.035}
    )
    """Metres: box width/length/thickness; cylinder radius/length; hemisphere sphere radius."""
    young: float = 5000.0
    """Young's modulus in Pa."""
    poisson: float = 0.3
    density: float = 100.0
    """kg/m^3; the original used 100, tissue-like is 1000."""
    target_vertices: int = 500
    """Mesh resolution: the mesher aims for about this many vertices."""
    stiffness_class_kpa: int | None = 5
    inside: bool | None = True
    """Sampled from the training distribution (True), outside it (False) or set by hand (None)."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        check_shape(self.shape)
        need = REQUIRED_DIMS[self.shape]
        missing = [k for k in need if k not in self.dims]
        if missing:
            raise ValueError(f"dims: {self.shape} needs {list(need)}, missing {missing}")
        extra = [k for k in self.dims if k not in need]
        if extra:
            raise ValueError(f"dims: {self.shape} takes {list(need)}, got unknown {extra}")
        for k, v in self.dims.items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"dims.{k}: must be a positive finite size in metres, got {v!r}")
            if v > 1.0:
                raise ValueError(f"dims.{k}: {v} m is larger than the 1 m workspace")
        if not (math.isfinite(self.young) and self.young > 0):
            raise ValueError(f"young: Young's modulus must be positive (Pa), got {self.young!r}")
        if not (math.isfinite(self.poisson) and 0.0 <= self.poisson < 0.5):
            raise ValueError(f"poisson: must be in [0, 0.5), got {self.poisson!r}")
        if not (math.isfinite(self.density) and self.density > 0):
            raise ValueError(f"density: must be positive (kg/m^3), got {self.density!r}")
        if not (50 <= self.target_vertices <= 20000):
            raise ValueError(f"target_vertices: must be in [50, 20000], got {self.target_vertices}")

    def to_dict(self) -> dict:
        return to_dict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ObjectParams:
        return from_dict(cls, data)

    @property
    def length_along_y(self) -> float:
        """Extent along the object's long (y) axis."""
        if self.shape == "hemisphere":
            return 2.0 * cap_base_radius(self.dims["radius"])
        return self.dims["length"]


def target_offset_range(params: ObjectParams) -> float:
    """The original's half-range m of random target offsets for this object (DESIGN.md 6).

    "box m = 0.8 x 0.7 x min(length, 0.3)" is read as the product 0.56 min(length, 0.3).
    """
    d = params.dims
    if params.shape == "box":
        return 0.8 * 0.7 * min(d["length"], 0.3)
    if params.shape == "cylinder":
        return 0.4 * d["length"]
    return 0.08 * d["radius"] / 0.2


def sample_target_offset(bound: np.ndarray | float, rng: np.random.Generator) -> np.ndarray:
    """dx ~ U(-m, m), dy ~ U(0, m), dz ~ U(0, m): sideways, away from the fixed side, upwards."""
    m = np.broadcast_to(np.asarray(bound, dtype=np.float64), (3,))
    return np.array([rng.uniform(-m[0], m[0]), rng.uniform(0.0, m[1]), rng.uniform(0.0, m[2])])


def cap_base_radius(sphere_radius: float) -> float:
    """Base radius of the spherical cap cut at half the sphere radius."""
    return sphere_radius * math.sqrt(0.75)


def _outside(rng: np.random.Generator, lo: float, hi: float) -> float:
    """Uniform below the minimum or above the maximum, by a fair coin."""
    if rng.random() < 0.5:
        return float(rng.uniform(lo * OUTSIDE_SPAN[0], lo))
    return float(np.nextafter(rng.uniform(hi, hi * OUTSIDE_SPAN[1]), np.inf))


def sample_dims(shape: str, inside: bool, rng: np.random.Generator) -> dict[str, float]:
    """Draw dimensions inside the training ranges or outside every one of them."""
    r = INSIDE_RANGES[check_shape(shape)]
    if shape == "box":
        if inside:
            w = float(rng.uniform(*r["width"]))
            length = float(rng.uniform(w, r["length"][1]))
            t = float(rng.uniform(*r["thickness"]))
        else:
            w = _outside(rng, *r["width"])
            lo, hi = r["length"]
            # Outside length, and never shorter than the width (the fixed side is a short end).
            if w < lo and rng.random() < 0.5:
                length = float(rng.uniform(w, lo))
            else:
                length = float(np.nextafter(rng.uniform(max(hi, w), hi * OUTSIDE_SPAN[1]), 1.0))
            t = _outside(rng, *r["thickness"])
        return {"width": w, "length": length, "thickness": t}
    pick = (lambda k: float(rng.uniform(*r[k]))) if inside else (lambda k: _outside(rng, *r[k]))
    return {k: pick(k) for k in r}


def sample_young(stiffness_kpa: int, inside: bool, rng: np.random.Generator) -> float:
    """Young's modulus (Pa): within 2 sd of the class mean inside, 2-4 sd away outside."""
    mean, sd = STIFFNESS_CLASSES_KPA[check_stiffness_class(stiffness_kpa)]
    if inside:
        while True:
            e = rng.normal(mean, sd)
            if abs(e - mean) <= 2 * sd:
                return float(e * 1000.0)
    k = rng.uniform(2.0, 4.0)
    sign = -1.0 if rng.random() < 0.5 else 1.0
    e = mean + sign * k * sd
    if e <= 0.05 * mean:  # a softer-than-possible draw flips to the stiff side
        e = mean + k * sd
    return float(e * 1000.0)


def sample_object(
    shape: str,
    stiffness_kpa: int,
    inside: bool,
    rng: np.random.Generator,
    target_vertices: int = 500,
    density: float = 100.0,
) -> ObjectParams:
    """One object of the given type from the inside or outside distribution."""
    return ObjectParams(
        shape=check_shape(shape),
        dims=sample_dims(shape, inside, rng),
        young=sample_young(stiffness_kpa, inside, rng),
        density=density,
        target_vertices=target_vertices,
        stiffness_class_kpa=int(stiffness_kpa),
        inside=bool(inside),
    )


def is_inside(params: ObjectParams) -> tuple[bool, bool]:
    """(every dimension inside its range, every dimension outside its range).

    Ranges are the marginal ones of INSIDE_RANGES; box length >= width is checked separately.
    """
    r = INSIDE_RANGES[params.shape]
    flags = [lo <= params.dims[k] <= hi for k, (lo, hi) in r.items()]
    return all(flags), not any(flags)


# ----------------------------------------------------------------------------------------------
# Meshing
# ----------------------------------------------------------------------------------------------


@dataclass
class TetMesh:
    """A tetrahedral mesh: vertices (N, 3) in metres, tets (M, 4) positively oriented."""

    vertices: np.ndarray
    tets: np.ndarray
    fixed: np.ndarray
    """Indices of the vertices pinned to the table (the fixed side)."""

    def volumes(self) -> np.ndarray:
        a, b, c, d = (self.vertices[self.tets[:, i]] for i in range(4))
        return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0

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


def _orient(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    tets = np.asarray(tets, dtype=np.int64).copy()
    a, b, c, d = (vertices[tets[:, i]] for i in range(4))
    vol = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)
    flip = vol < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    return tets[np.abs(vol) > 1e-15]


def _grid_counts(sizes: tuple[float, ...], target: int) -> list[int]:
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


def box_mesh(width: float, length: float, thickness: float, target: int) -> TetMesh:
    """Structured grid, each cell split into six tetrahedra sharing its main diagonal."""
    nx, ny, nz = _grid_counts((width, length, thickness), target)
    xs = np.linspace(-width / 2, width / 2, nx)
    ys = np.linspace(-length / 2, length / 2, ny)
    zs = np.linspace(0.0, thickness, nz)
    gx, gy, gz = np.meshgrid(xs, ys, zs, indexing="ij")
    verts = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    idx = np.arange(nx * ny * nz).reshape(nx, ny, nz)
    c = [
        idx[a : nx - 1 + a, b : ny - 1 + b, k : nz - 1 + k].ravel()
        for a in (0, 1)
        for b in (0, 1)
        for k in (0, 1)
    ]
    # corners: c[0]=000 c[1]=001 c[2]=010 c[3]=011 c[4]=100 c[5]=101 c[6]=110 c[7]=111
    v0, v7 = c[0], c[7]
    ring = [c[4], c[6], c[2], c[3], c[1], c[5]]
    tets = np.concatenate(
        [np.stack([v0, ring[i], ring[(i + 1) % 6], v7], axis=1) for i in range(6)]
    )
    fixed = idx[:, 0, :].ravel()
    return TetMesh(verts, _orient(verts, tets), fixed)


def _tetrahedralize(
    vertices: np.ndarray, faces: np.ndarray, target: int
) -> tuple[np.ndarray, np.ndarray]:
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


def _ring(radius: float, z: float, spacing: float, minimum: int = 6) -> np.ndarray:
    """A ring of points starting at angle 0 (the stitching relies on that order)."""
    n = max(minimum, int(round(2 * math.pi * radius / spacing)))
    ph = 2 * math.pi * np.arange(n) / n
    return np.stack([radius * np.cos(ph), radius * np.sin(ph), np.full(n, z)], axis=1)


class _SurfaceBuilder:
    """Closed surfaces made of coaxial rings (about z), stitched band by band."""

    def __init__(self) -> None:
        self.verts: list[np.ndarray] = []
        self.faces: list[tuple[int, int, int]] = []
        self.prev: list[int] | None = None

    def add(self, points: np.ndarray) -> None:
        start = len(self.verts)
        self.verts.extend(np.atleast_2d(points))
        ring = list(range(start, len(self.verts)))
        if self.prev is not None:
            self.faces += _stitch(self.prev, ring, self.verts)
        self.prev = ring

    def disk(self, radius: float, z: float, spacing: float, inward: bool) -> None:
        """Concentric rings from the rim to the centre (inward) or from the centre out."""
        n = max(1, int(round(radius / spacing)))
        radii = [radius * i / n for i in range(n + 1)]
        for r in radii[::-1] if inward else radii:
            self.add(np.array([[0.0, 0.0, z]]) if r == 0 else _ring(r, z, spacing))

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        v = np.array(self.verts)
        return v, _outward(v, np.array(self.faces, dtype=np.int64))


def _mesh_to_target(surface, target: int, spacing0: float) -> tuple[np.ndarray, np.ndarray]:
    """Re-space the surface until tetgen's vertex count is near `target` (a few cheap tries)."""
    spacing = spacing0
    best = None
    for _ in range(5):
        nodes, elems = _tetrahedralize(*surface(spacing), target)
        err = abs(len(nodes) - target) / target
        if best is None or err < best[0]:
            best = (err, nodes, elems)
        if err < 0.12:
            break
        spacing *= (len(nodes) / target) ** 0.45
    return best[1], best[2]


def cylinder_surface(radius: float, length: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder surface along z from 0 to `length`."""
    sb = _SurfaceBuilder()
    sb.disk(radius, 0.0, spacing, inward=False)
    n_len = max(1, int(round(length / spacing)))
    for i in range(1, n_len):
        sb.add(_ring(radius, length * i / n_len, spacing))
    sb.disk(radius, length, spacing, inward=True)
    return sb.result()


def cylinder_mesh(radius: float, length: float, target: int) -> TetMesh:
    """A cylinder lying on its side along y, resting on the table, fixed at its -y end cap."""
    spacing = (math.pi * radius**2 * length / target) ** (1 / 3) * 1.1
    nodes, elems = _mesh_to_target(lambda s: cylinder_surface(radius, length, s), target, spacing)
    # z-axis cylinder from 0..length -> y-axis from -length/2..length/2, resting on z = 0, with
    # the rings' angle-0 vertices (one per ring) on the table line.
    nodes = np.stack([-nodes[:, 1], nodes[:, 2] - length / 2, radius - nodes[:, 0]], axis=1)
    fixed = np.flatnonzero(nodes[:, 1] <= -length / 2 + 1e-7)
    return TetMesh(nodes, _orient(nodes, elems), fixed)


def cap_surface(sphere_radius: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of the spherical cap cut at half the radius, base on z = 0."""
    r = sphere_radius
    theta_max = math.acos(0.5)  # polar angle of the cut: cos(theta) = 1/2
    n_rings = max(3, int(round(r * theta_max / spacing)))
    sb = _SurfaceBuilder()
    sb.add(np.array([[0.0, 0.0, r / 2]]))
    for i in range(1, n_rings + 1):
        th = theta_max * i / n_rings
        sb.add(_ring(r * math.sin(th), r * math.cos(th) - r / 2, spacing, minimum=8))
    base_r = cap_base_radius(r)
    n_base = max(1, int(round(base_r / spacing)))
    for i in range(n_base - 1, -1, -1):
        rr = base_r * i / n_base
        sb.add(np.array([[0.0, 0.0, 0.0]]) if i == 0 else _ring(rr, 0.0, spacing))
    return sb.result()


def _stitch(a: list[int], b: list[int], verts: list[np.ndarray]) -> list[tuple[int, int, int]]:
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


def _outward(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Orient every face away from the solid's centroid (valid for convex solids)."""
    c = v.mean(axis=0)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = np.einsum("ij,ij->i", n, v[f].mean(axis=1) - c) < 0
    f = f.copy()
    f[flip] = f[flip][:, ::-1]
    return f


def hemisphere_mesh(sphere_radius: float, target: int) -> TetMesh:
    """Spherical cap (cut at half the radius) on the table, fixed along its -y side."""
    base_r = cap_base_radius(sphere_radius)
    vol = math.pi * (sphere_radius / 2) ** 2 * (3 * sphere_radius - sphere_radius / 2) / 3
    spacing = (vol / target) ** (1 / 3)
    nodes, elems = _mesh_to_target(lambda s: cap_surface(sphere_radius, s), target, spacing)
    # The fixed side: base vertices in the 15 % of the diameter nearest the -y extreme.
    fixed = np.flatnonzero((nodes[:, 1] < -base_r * 0.7) & (nodes[:, 2] < 1e-7))
    return TetMesh(nodes, _orient(nodes, elems), fixed)


def build_mesh(params: ObjectParams) -> TetMesh:
    """The tet mesh of an object, in the object frame (base on z = 0, long axis along y)."""
    d = params.dims
    if params.shape == "box":
        return box_mesh(d["width"], d["length"], d["thickness"], params.target_vertices)
    if params.shape == "cylinder":
        return cylinder_mesh(d["radius"], d["length"], params.target_vertices)
    return hemisphere_mesh(d["radius"], params.target_vertices)
