"""Deformable objects: one description (`ObjectSpec`), the families' size and stiffness
distributions, their tetrahedral meshes, mesh files, and the fixed (pinned) region.

Every object lies on the table (z = 0) with its long axis along +y and, by default, its fixed
side at the -y end, so the robot (on the +y side) pulls the free end, as in the original set-up.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from deformernet.config import (
    STIFFNESS_KPA,
    TARGET_VERTICES,
    from_dict,
    to_dict,
)
from deformernet.geometry.mesh import (
    MeshError,
    RingSurfaceBuilder,
    TetMesh,
    grid_counts,
    mesh_to_target,
    orient_tets,
    ring,
)
from deformernet.geometry.mesh_io import (
    MESH_SUFFIXES,
    is_mesh_path,
    load_object_mesh,
    parse_placement,
    parse_scale,
    place_vertices,
)

SHAPES = ("box", "cylinder", "hemisphere")
"""The paper's primitives (the shipped models are trained on these)."""
NEW_FAMILIES = ("ellipsoid", "capsule", "blob")
"""Procedural families for training diversity and held-out tests."""
FAMILIES = SHAPES + NEW_FAMILIES
"""Every procedural family with inside/outside size ranges."""
NAMED_OBJECTS = ("tissue", "kidney")
"""Fixed objects that `--object` also accepts by name."""
MESH_FAMILY = "mesh"
"""An object read from a mesh file (`ObjectSpec.mesh`)."""
STIFFNESS_CLASSES_KPA = {1: (1.0, 0.2), 5: (5.0, 1.0), 10: (10.0, 1.0)}
"""Young's modulus classes: mean and standard deviation in kPa (docs/design.md 6)."""

# Training ("inside") ranges in metres. Box length is U(width, 0.21): its range depends on width.
INSIDE_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "box": {"width": (0.07, 0.14), "length": (0.07, 0.21), "thickness": (0.028, 0.042)},
    "cylinder": {"radius": (0.015, 0.03), "length": (0.115, 0.20)},
    "hemisphere": {"radius": (0.10, 0.15)},
    # Organ-like: an ellipsoid cut flat at the base (length along y, width x, height z).
    "ellipsoid": {"length": (0.09, 0.15), "width": (0.05, 0.09), "height": (0.03, 0.05)},
    # A tube with round ends lying on its side (length includes both caps).
    "capsule": {"radius": (0.018, 0.032), "length": (0.10, 0.18)},
    # A flat-based ellipsoid with smooth radial noise (`BLOB_NOISE`), seeded by `shape_seed`.
    "blob": {"length": (0.08, 0.14), "width": (0.05, 0.08), "height": (0.035, 0.055)},
}
# How far outside the training range "outside" objects go, as a factor of the range limit.
OUTSIDE_SPAN = (0.6, 1.45)
REQUIRED_DIMS = {k: tuple(v) for k, v in INSIDE_RANGES.items()}
DEFAULT_DIMS: dict[str, dict[str, float]] = {
    "box": {"width": 0.10, "length": 0.16, "thickness": 0.035},
    "cylinder": {"radius": 0.02, "length": 0.15},
    "hemisphere": {"radius": 0.12},
    "ellipsoid": {"length": 0.12, "width": 0.07, "height": 0.04},
    "capsule": {"radius": 0.025, "length": 0.14},
    "blob": {"length": 0.11, "width": 0.07, "height": 0.045},
}
"""A typical object per family (the organ-like ellipsoid is 12 x 7 x 4 cm)."""
ELLIPSOID_CUT = 0.5
"""The flat base cuts the ellipsoid at this fraction of its vertical semi-axis below the centre."""
BLOB_NOISE = 0.15
"""Largest relative radial deviation of a blob from its ellipsoid."""
FAMILY_FIXED_FRACTION = 0.12
"""New families and meshes pin every vertex within this fraction of the length of the -y end."""
ASSETS = Path(__file__).resolve().parent.parent / "assets"
KIDNEY_FILE = ASSETS / "kidney.obj"
TISSUE_DIMS = {"width": 0.15, "length": 0.20, "thickness": 0.015}
"""The retraction tissue layer (m): a box flex of tissue density."""
TISSUE_DENSITY = 1000.0


def check_shape(shape: str) -> str:
    """A primitive name (the shipped models and the paper's datasets use only these)."""
    if shape not in SHAPES:
        raise ValueError(f"shape: unknown object type {shape!r}; choose one of {', '.join(SHAPES)}")
    return shape


def check_family(family: str) -> str:
    if family not in FAMILIES and family != MESH_FAMILY:
        raise ValueError(
            f"family: unknown object type {family!r}; choose one of {', '.join(FAMILIES)} or "
            f"{MESH_FAMILY!r}"
        )
    return family


def _unknown_object(name: str) -> ValueError:
    """The error for an `--object` that is neither a family, a named object nor a mesh file
    (`object_from_name` and `ObjectOptions.validate` raise the same one)."""
    return ValueError(
        f"object: {name!r} is neither a family ({', '.join(FAMILIES)}), "
        f"{' nor '.join(NAMED_OBJECTS)}, nor a mesh file ({', '.join(MESH_SUFFIXES)})"
    )


def check_stiffness_class(kpa: int | float) -> int:
    if kpa not in STIFFNESS_CLASSES_KPA:
        raise ValueError(
            f"stiffness: unknown class {kpa!r} kPa; choose one of {sorted(STIFFNESS_CLASSES_KPA)}"
        )
    return int(kpa)


# ----------------------------------------------------------------------------------------------
# The fixed region
# ----------------------------------------------------------------------------------------------

_AXES = {"x": 0, "y": 1, "z": 2}
_FACE_NAMES = {"bottom": "-z", "base": "-z", "top": "+z"}
_HALF = re.compile(r"^([xyz])\s*(<=?|>=?)\s*([-+]?[0-9.eE+-]+)\s*(%?)$")


@dataclass(frozen=True)
class FixedRegion:
    """A parsed `ObjectSpec.fixed`: 'default', a half-space, a named face or vertex indices."""

    kind: str
    axis: int = 1
    below: bool = True
    value: float = 0.0
    fraction: bool = False
    indices: tuple[int, ...] = ()


def parse_fixed(text: str | None) -> FixedRegion:
    """'y<0.012' (object-frame metres), 'y<10%' (fraction of the extent from the low end),
    'face:-y' / '-y' / 'bottom' (a named face), 'vertices:0,4,9' (indices), None = default."""
    if text is None or str(text).strip() in ("", "default"):
        return FixedRegion("default")
    t = str(text).strip().lower()
    t = _FACE_NAMES.get(t.removeprefix("face:"), t.removeprefix("face:"))
    if len(t) == 2 and t[0] in "+-" and t[1] in _AXES:
        return FixedRegion("face", axis=_AXES[t[1]], below=t[0] == "-")
    m = _HALF.match(t)
    if m:
        try:
            value = float(m.group(3))
        except ValueError:
            value = math.nan
        pct = m.group(4) == "%"
        if math.isfinite(value) and (not pct or 0.0 < value < 100.0):
            return FixedRegion(
                "halfspace",
                axis=_AXES[m.group(1)],
                below=m.group(2).startswith("<"),
                value=value / 100.0 if pct else value,
                fraction=pct,
            )
    body = t.removeprefix("vertices:")
    if re.fullmatch(r"\d+(\s*,\s*\d+)*", body):
        return FixedRegion("vertices", indices=tuple(int(s) for s in body.split(",")))
    raise ValueError(
        f"fixed: cannot read {text!r}; use a half-space like 'y<0.012' or 'y<10%', a face like "
        "'-y' or 'bottom', or 'vertices:0,4,9'"
    )


def select_fixed(vertices: np.ndarray, region: FixedRegion, default: np.ndarray) -> np.ndarray:
    """Indices of the pinned vertices; at least 3 and never all of them."""
    v = np.asarray(vertices, dtype=np.float64)
    if region.kind == "default":
        idx = np.asarray(default, dtype=np.int64)
    elif region.kind == "vertices":
        idx = np.unique(np.asarray(region.indices, dtype=np.int64))
        if idx.size and (idx.max() >= len(v)):
            raise ValueError(
                f"fixed: vertex index {int(idx.max())} out of range (mesh has {len(v)} vertices)"
            )
    else:
        c = v[:, region.axis]
        lo, hi = float(c.min()), float(c.max())
        if region.kind == "face":
            tol = 1e-6 + 1e-6 * (hi - lo)
            idx = np.flatnonzero(c <= lo + tol if region.below else c >= hi - tol)
        else:
            thr = lo + region.value * (hi - lo) if region.fraction else region.value
            idx = np.flatnonzero(c <= thr if region.below else c >= thr)
    if len(idx) < 3:
        raise ValueError(
            f"fixed: the region pins only {len(idx)} vertices (at least 3 needed); widen it "
            "(e.g. 'y<10%')"
        )
    if len(idx) >= 0.9 * len(v):
        raise ValueError(
            f"fixed: the region pins {len(idx)} of {len(v)} vertices; leave the object free to move"
        )
    return idx


# ----------------------------------------------------------------------------------------------
# The object description
# ----------------------------------------------------------------------------------------------

_LEGACY_KEYS = {"shape": "family", "stiffness_class_kpa": "stiffness_kpa"}


@dataclass
class ObjectSpec:
    """Everything that defines one simulated object; round-trips through JSON.

    `ObjectSpec.from_dict` also reads the old `ObjectParams` JSON (keys `shape`,
    `stiffness_class_kpa`) that dataset meta and run folders hold.
    """

    family: str = "box"
    """box, cylinder, hemisphere, ellipsoid, capsule, blob, or 'mesh' (read from `mesh`)."""
    dims: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_DIMS["box"]))
    """Metres: box width/length/thickness; cylinder and capsule radius/length; hemisphere sphere
    radius; ellipsoid and blob length/width/height; empty for meshes."""
    young: float = 5000.0
    """Young's modulus in Pa."""
    poisson: float = 0.3
    density: float = 100.0
    """kg/m^3; the original used 100, tissue-like is 1000."""
    target_vertices: int = 500
    """Mesh resolution: the mesher aims for about this many vertices."""
    stiffness_kpa: int | None = 5
    """The stiffness class (1, 5, 10 kPa) `young` was drawn from; None when set by hand."""
    inside: bool | None = True
    """Sampled from the training distribution (True), outside it (False) or set by hand (None)."""
    fixed: str | None = None
    """The pinned region (see `parse_fixed`); None = the family's (-y end)."""
    mesh: str | None = None
    """Mesh file (OBJ, STL, PLY, OFF surface; .msh, .vtu, .vtk tetrahedra) for family 'mesh'."""
    mesh_scale: float = 1.0
    """Multiplies the file's coordinates (0.001 for a file in millimetres)."""
    placement: str = "table"
    """Meshes: 'table' (rest on it, long axis +y), 'as-is', or a pose 'x y z qw qx qy qz'."""
    shape_seed: int = 0
    """The blob's noise seed."""
    name: str | None = None
    """Label for results; None = the family (or the mesh file's stem)."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        check_family(self.family)
        if self.family == MESH_FAMILY:
            if not self.mesh:
                raise ValueError("mesh: family 'mesh' needs a mesh file path")
            if Path(self.mesh).suffix.lower() not in MESH_SUFFIXES:
                raise ValueError(
                    f"mesh: {self.mesh} has an unknown suffix; use {', '.join(MESH_SUFFIXES)}"
                )
            if self.dims:
                raise ValueError(f"dims: a mesh object takes none, got {sorted(self.dims)}")
            if not (math.isfinite(self.mesh_scale) and self.mesh_scale > 0):
                raise ValueError(f"mesh_scale: must be positive, got {self.mesh_scale!r}")
            try:
                parse_placement(self.placement)
            except MeshError as exc:
                raise ValueError(str(exc)) from None
        else:
            if self.mesh is not None:
                raise ValueError(f"mesh: only family 'mesh' reads a file, not {self.family!r}")
            need = REQUIRED_DIMS[self.family]
            missing = [k for k in need if k not in self.dims]
            if missing:
                raise ValueError(f"dims: {self.family} needs {list(need)}, missing {missing}")
            extra = [k for k in self.dims if k not in need]
            if extra:
                raise ValueError(f"dims: {self.family} takes {list(need)}, got unknown {extra}")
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
        if self.stiffness_kpa is not None:
            check_stiffness_class(self.stiffness_kpa)
        parse_fixed(self.fixed)

    def to_dict(self) -> dict:
        return to_dict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ObjectSpec:
        """From `to_dict` output or an old ObjectParams dict."""
        if not isinstance(data, dict):
            raise ValueError(f"ObjectSpec: expected a JSON object, got {type(data).__name__}")
        data = {_LEGACY_KEYS.get(k, k): v for k, v in data.items()}
        return from_dict(ObjectSpec, data)

    @property
    def shape(self) -> str:
        """The family (the old `ObjectParams.shape`), kept for readers of old code and data."""
        return self.family

    @property
    def label(self) -> str:
        """What results are labelled with."""
        if self.name:
            return self.name
        if self.family == MESH_FAMILY:
            return Path(str(self.mesh)).stem
        return self.family

    @property
    def length_along_y(self) -> float:
        """Extent along the object's long (y) axis."""
        if self.family == "hemisphere":
            return 2.0 * cap_base_radius(self.dims["radius"])
        if self.family in ("box", "cylinder", "capsule", "ellipsoid"):
            return self.dims["length"]
        return float(np.ptp(build_mesh(self).vertices[:, 1]))  # blob and meshes: measured


class ObjectParams(ObjectSpec):
    """The old name of ObjectSpec, kept so that code and JSON written before it keep working:
    accepts `shape=` and `stiffness_class_kpa=` as well as the new keywords."""

    def __init__(self, *args, **kwargs) -> None:
        if "stiffness_class_kpa" in kwargs:
            kwargs["stiffness_kpa"] = kwargs.pop("stiffness_class_kpa")
        if "shape" in kwargs:
            kwargs["family"] = kwargs.pop("shape")
        super().__init__(*args, **kwargs)

    @classmethod
    def from_dict(cls, data: dict) -> ObjectSpec:
        return ObjectSpec.from_dict(data)


def tissue_spec(
    young: float = 5000.0, target_vertices: int = 500, dims: dict[str, float] | None = None
) -> ObjectSpec:
    """The retraction tissue layer: a box of tissue density (the retraction scene drapes it)."""
    return ObjectSpec(
        family="box",
        dims=dict(dims or TISSUE_DIMS),
        young=float(young),
        density=TISSUE_DENSITY,
        target_vertices=int(target_vertices),
        stiffness_kpa=None,
        inside=None,
        name="tissue",
    )


def kidney_spec(young: float = 5000.0, target_vertices: int = 500) -> ObjectSpec:
    """The shipped kidney mesh (`assets/kidney.obj`) as a deformable object."""
    return ObjectSpec(
        family=MESH_FAMILY,
        dims={},
        young=float(young),
        density=TISSUE_DENSITY,
        target_vertices=int(target_vertices),
        stiffness_kpa=None,
        inside=None,
        mesh=str(KIDNEY_FILE),
        name="kidney",
    )


def target_offset_range(params: ObjectSpec) -> float:
    """The half-range m of random target offsets for this object (docs/design.md 6).

    "box m = 0.8 x 0.7 x min(length, 0.3)" is read as the product 0.56 min(length, 0.3). New
    families: ellipsoid and blob 0.35 length (4.2 cm for the 12 cm organ), capsule 0.4 length
    like the cylinder; meshes 0.3 of their length along y.
    """
    d = params.dims
    if params.family == "box":
        return 0.8 * 0.7 * min(d["length"], 0.3)
    if params.family in ("cylinder", "capsule"):
        return 0.4 * d["length"]
    if params.family == "hemisphere":
        return 0.08 * d["radius"] / 0.2
    if params.family in ("ellipsoid", "blob"):
        return 0.35 * d["length"]
    return 0.3 * params.length_along_y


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
    r = INSIDE_RANGES[check_family(shape)]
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
    if not inside and shape in ("ellipsoid", "blob", "capsule"):
        # Length first; a short outside object takes the low side of its cross-section, so
        # the long axis stays along y (the fixed side a short end) and a capsule stays longer
        # than its two caps.
        across = "radius" if shape == "capsule" else "width"
        length = _outside(rng, *r["length"])
        lo, hi = r[across]
        if length < r["length"][0]:
            side = float(rng.uniform(lo * OUTSIDE_SPAN[0], lo))
        else:
            side = _outside(rng, lo, hi)
        out = {"length": length, across: side}
        if "height" in r:
            out["height"] = _outside(rng, *r["height"])
        return {k: out[k] for k in r}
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


def object_from_name(
    name: str,
    stiffness_kpa: int,
    rng: np.random.Generator,
    target_vertices: int = 500,
    density: float | None = None,
    fixed: str | None = None,
    mesh_units: str | float | None = None,
    placement: str | None = None,
) -> ObjectSpec:
    """A fixed-size object named by `--object`: 'tissue', 'kidney' or a mesh file (its
    Young's modulus drawn from the stiffness class, inside)."""
    young = sample_young(stiffness_kpa, True, rng)
    if name == "tissue":
        spec = tissue_spec(young, target_vertices)
    elif name == "kidney":
        spec = kidney_spec(young, target_vertices)
    elif is_mesh_path(name):
        try:
            scale = parse_scale(mesh_units)
        except MeshError as exc:
            raise ValueError(str(exc)) from None
        spec = ObjectSpec(
            family=MESH_FAMILY,
            dims={},
            young=young,
            target_vertices=target_vertices,
            stiffness_kpa=None,
            inside=None,
            mesh=str(name),
            mesh_scale=scale,
            placement=placement or "table",
        )
    else:
        raise _unknown_object(name)
    spec.stiffness_kpa = int(stiffness_kpa)
    if density is not None:
        spec.density = float(density)
    if fixed is not None:
        spec.fixed = fixed
    spec.validate()
    return spec


def sample_object(
    shape: str,
    stiffness_kpa: int,
    inside: bool,
    rng: np.random.Generator,
    target_vertices: int = 500,
    density: float = 100.0,
    fixed: str | None = None,
    mesh_units: str | float | None = None,
    placement: str | None = None,
) -> ObjectSpec:
    """One object of a family from the inside or outside distribution; `shape` may also name
    'tissue', 'kidney' or a mesh file (fixed size, stiffness drawn inside its class)."""
    if shape not in FAMILIES:  # tissue and kidney keep their tissue density
        dens = density if is_mesh_path(shape) else None
        return object_from_name(
            shape, stiffness_kpa, rng, target_vertices, dens, fixed, mesh_units, placement
        )
    dims = sample_dims(shape, inside, rng)
    young = sample_young(stiffness_kpa, inside, rng)
    seed = int(rng.integers(2**31)) if shape == "blob" else 0
    return ObjectSpec(
        family=shape,
        dims=dims,
        young=young,
        density=density,
        target_vertices=target_vertices,
        stiffness_kpa=int(stiffness_kpa),
        inside=bool(inside),
        fixed=fixed,
        shape_seed=seed,
    )


def is_inside(params: ObjectSpec) -> tuple[bool, bool]:
    """(every dimension inside its range, every dimension outside its range).

    Ranges are the marginal ones of INSIDE_RANGES; box length >= width is checked separately.
    """
    r = INSIDE_RANGES[params.family]
    flags = [lo <= params.dims[k] <= hi for k, (lo, hi) in r.items()]
    return all(flags), not any(flags)


# ----------------------------------------------------------------------------------------------
# Meshing of the primitives
# ----------------------------------------------------------------------------------------------


def box_mesh(width: float, length: float, thickness: float, target: int) -> TetMesh:
    """Structured grid, each cell split into six tetrahedra sharing its main diagonal."""
    nx, ny, nz = grid_counts((width, length, thickness), target)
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
    return TetMesh(verts, orient_tets(verts, tets), fixed)


def cylinder_surface(radius: float, length: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder surface along z from 0 to `length`."""
    sb = RingSurfaceBuilder()
    sb.disk(radius, 0.0, spacing, inward=False)
    n_len = max(1, int(round(length / spacing)))
    for i in range(1, n_len):
        sb.add(ring(radius, length * i / n_len, spacing))
    sb.disk(radius, length, spacing, inward=True)
    return sb.result()


def cylinder_mesh(radius: float, length: float, target: int) -> TetMesh:
    """A cylinder lying on its side along y, resting on the table, fixed at its -y end cap."""
    spacing = (math.pi * radius**2 * length / target) ** (1 / 3) * 1.1
    nodes, elems = mesh_to_target(lambda s: cylinder_surface(radius, length, s), target, spacing)
    # z-axis cylinder from 0..length -> y-axis from -length/2..length/2, resting on z = 0, with
    # the rings' angle-0 vertices (one per ring) on the table line.
    nodes = np.stack([-nodes[:, 1], nodes[:, 2] - length / 2, radius - nodes[:, 0]], axis=1)
    fixed = np.flatnonzero(nodes[:, 1] <= -length / 2 + 1e-7)
    return TetMesh(nodes, orient_tets(nodes, elems), fixed)


def cap_surface(sphere_radius: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of the spherical cap cut at half the radius, base on z = 0."""
    r = sphere_radius
    theta_max = math.acos(0.5)  # polar angle of the cut: cos(theta) = 1/2
    n_rings = max(3, int(round(r * theta_max / spacing)))
    sb = RingSurfaceBuilder()
    sb.add(np.array([[0.0, 0.0, r / 2]]))
    for i in range(1, n_rings + 1):
        th = theta_max * i / n_rings
        sb.add(ring(r * math.sin(th), r * math.cos(th) - r / 2, spacing, minimum=8))
    base_r = cap_base_radius(r)
    n_base = max(1, int(round(base_r / spacing)))
    for i in range(n_base - 1, -1, -1):
        rr = base_r * i / n_base
        sb.add(np.array([[0.0, 0.0, 0.0]]) if i == 0 else ring(rr, 0.0, spacing))
    return sb.result()


def hemisphere_mesh(sphere_radius: float, target: int) -> TetMesh:
    """Spherical cap (cut at half the radius) on the table, fixed along its -y side."""
    base_r = cap_base_radius(sphere_radius)
    vol = math.pi * (sphere_radius / 2) ** 2 * (3 * sphere_radius - sphere_radius / 2) / 3
    spacing = (vol / target) ** (1 / 3)
    nodes, elems = mesh_to_target(lambda s: cap_surface(sphere_radius, s), target, spacing)
    # The fixed side: base vertices in the 15 % of the diameter nearest the -y extreme.
    fixed = np.flatnonzero((nodes[:, 1] < -base_r * 0.7) & (nodes[:, 2] < 1e-7))
    return TetMesh(nodes, orient_tets(nodes, elems), fixed)


# ----------------------------------------------------------------------------------------------
# Meshing of the new families and of mesh files
# ----------------------------------------------------------------------------------------------


def _ellipse_ring(ax: float, by: float, z: float, spacing: float, minimum: int = 8) -> np.ndarray:
    """Points on an ellipse (semi-axes ax along x, by along y) starting at angle 0."""
    h = ((ax - by) / (ax + by)) ** 2 if ax + by > 0 else 0.0
    perimeter = math.pi * (ax + by) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))
    n = max(minimum, int(round(perimeter / spacing)))
    ph = 2 * math.pi * np.arange(n) / n
    return np.stack([ax * np.cos(ph), by * np.sin(ph), np.full(n, z)], axis=1)


def flat_ellipsoid_surface(
    length: float, width: float, height: float, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of an ellipsoid cut flat at its base (z = 0): semi-axes width/2 along x,
    length/2 along y; the cut is `ELLIPSOID_CUT` of the vertical semi-axis below the centre."""
    a, b = width / 2, length / 2
    c = height / (1.0 + ELLIPSOID_CUT)
    theta_cut = math.acos(-ELLIPSOID_CUT)
    meridian = theta_cut * math.sqrt((b * b + c * c) / 2)
    n_rings = max(3, int(round(meridian / spacing)))
    sb = RingSurfaceBuilder()
    sb.add(np.array([[0.0, 0.0, c]]))
    for i in range(1, n_rings + 1):
        th = theta_cut * i / n_rings
        sb.add(_ellipse_ring(a * math.sin(th), b * math.sin(th), c * math.cos(th), spacing))
    s = math.sin(theta_cut)
    n_base = max(1, int(round(b * s / spacing)))
    z_base = -ELLIPSOID_CUT * c
    for i in range(n_base - 1, -1, -1):
        f = i / n_base
        if i == 0:
            sb.add(np.array([[0.0, 0.0, z_base]]))
        else:
            sb.add(_ellipse_ring(a * s * f, b * s * f, z_base, spacing, minimum=6))
    v, faces = sb.result()
    v[:, 2] -= z_base
    return v, faces


def blob_noise(directions: np.ndarray, seed: int, amplitude: float = BLOB_NOISE) -> np.ndarray:
    """Smooth relative radial noise in [-amplitude, amplitude] on unit directions."""
    rng = np.random.default_rng(int(seed))
    k = 6
    d = rng.normal(size=(k, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    freq = rng.uniform(1.5, 3.5, k)
    phase = rng.uniform(0.0, 2 * math.pi, k)
    w = rng.uniform(0.5, 1.0, k)
    n = (w * np.sin(directions @ d.T * freq + phase)).sum(axis=1) / w.sum()
    return amplitude * n


def blob_surface(
    length: float, width: float, height: float, seed: int, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """The flat-based ellipsoid, every point scaled from the base centre by 1 + noise of its
    direction: star-shaped about that point, so the surface stays simple and the base flat."""
    v, faces = flat_ellipsoid_surface(length, width, height, spacing)
    r = np.linalg.norm(v, axis=1)
    u = np.divide(v, r[:, None], out=np.zeros_like(v), where=r[:, None] > 0)
    return v * (1.0 + blob_noise(u, seed))[:, None], faces


def capsule_surface(radius: float, length: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed capsule surface along z from 0 to `length` (hemispherical ends of `radius`)."""
    straight = max(length - 2 * radius, 0.0)
    n_cap = max(3, int(round(0.5 * math.pi * radius / spacing)))
    sb = RingSurfaceBuilder()
    sb.add(np.array([[0.0, 0.0, 0.0]]))
    for i in range(1, n_cap + 1):
        th = 0.5 * math.pi * i / n_cap
        sb.add(ring(radius * math.sin(th), radius * (1 - math.cos(th)), spacing, minimum=8))
    n_len = max(1, int(round(straight / spacing)))
    for i in range(1, n_len):
        sb.add(ring(radius, radius + straight * i / n_len, spacing, minimum=8))
    for i in range(n_cap, 0, -1):
        th = 0.5 * math.pi * i / n_cap
        z = length - radius * (1 - math.cos(th))
        sb.add(ring(radius * math.sin(th), z, spacing, minimum=8))
    sb.add(np.array([[0.0, 0.0, length]]))
    return sb.result()


def _pin_low_y(nodes: np.ndarray, fraction: float = FAMILY_FIXED_FRACTION) -> np.ndarray:
    y = nodes[:, 1]
    return np.flatnonzero(y <= y.min() + fraction * np.ptp(y))


def ellipsoid_mesh(length: float, width: float, height: float, target: int) -> TetMesh:
    """The organ-like ellipsoid on its flat base, long axis along y, fixed at its -y end."""
    vol = math.pi / 6 * length * width * height * 0.9
    spacing = (vol / target) ** (1 / 3) * 1.1
    nodes, elems = mesh_to_target(
        lambda s: flat_ellipsoid_surface(length, width, height, s), target, spacing
    )
    return TetMesh(nodes, orient_tets(nodes, elems), _pin_low_y(nodes))


def blob_mesh(length: float, width: float, height: float, seed: int, target: int) -> TetMesh:
    """A randomly perturbed flat-based ellipsoid (seeded), fixed at its -y end."""
    vol = math.pi / 6 * length * width * height * 0.9
    spacing = (vol / target) ** (1 / 3) * 1.1
    nodes, elems = mesh_to_target(
        lambda s: blob_surface(length, width, height, seed, s), target, spacing
    )
    return TetMesh(nodes, orient_tets(nodes, elems), _pin_low_y(nodes))


def capsule_mesh(radius: float, length: float, target: int) -> TetMesh:
    """A capsule lying on its side along y, resting on the table, fixed at its -y end."""
    vol = math.pi * radius**2 * (length - 2 * radius / 3)
    spacing = (vol / target) ** (1 / 3) * 1.1
    nodes, elems = mesh_to_target(lambda s: capsule_surface(radius, length, s), target, spacing)
    nodes = np.stack([-nodes[:, 1], nodes[:, 2] - length / 2, radius - nodes[:, 0]], axis=1)
    return TetMesh(nodes, orient_tets(nodes, elems), _pin_low_y(nodes))


@functools.lru_cache(maxsize=16)
def _file_mesh(
    path: str, mtime_ns: int, scale: float, placement: str, target: int
) -> tuple[np.ndarray, np.ndarray]:
    v, t = load_object_mesh(path, target, scale)
    v = place_vertices(v, placement)
    if v[:, 2].min() < -1e-6:
        raise MeshError(
            f"{path}: placed {placement!r}, the object reaches {-v[:, 2].min() * 1000:.1f} mm "
            "below the table; use placement 'table' or lift the pose"
        )
    return v, orient_tets(v, t)


def mesh_file_mesh(params: ObjectSpec) -> TetMesh:
    """A mesh file's tet mesh placed in the object frame, fixed at its -y end by default."""
    p = Path(str(params.mesh))
    if not p.is_file():
        raise MeshError(f"{p}: no such mesh file")
    v, t = _file_mesh(
        str(p.resolve()),
        p.stat().st_mtime_ns,
        float(params.mesh_scale),
        params.placement,
        int(params.target_vertices),
    )
    return TetMesh(v.copy(), t.copy(), _pin_low_y(v))


def _family_mesh(params: ObjectSpec) -> TetMesh:
    d = params.dims
    n = params.target_vertices
    f = params.family
    if f == "box":
        return box_mesh(d["width"], d["length"], d["thickness"], n)
    if f == "cylinder":
        return cylinder_mesh(d["radius"], d["length"], n)
    if f == "hemisphere":
        return hemisphere_mesh(d["radius"], n)
    if f == "ellipsoid":
        return ellipsoid_mesh(d["length"], d["width"], d["height"], n)
    if f == "capsule":
        return capsule_mesh(d["radius"], d["length"], n)
    if f == "blob":
        return blob_mesh(d["length"], d["width"], d["height"], params.shape_seed, n)
    return mesh_file_mesh(params)


def build_mesh(params: ObjectSpec) -> TetMesh:
    """The tet mesh of an object, in the object frame (base on z = 0, long axis along y), with
    its fixed region (`ObjectSpec.fixed`, else the family's -y end)."""
    mesh = _family_mesh(params)
    region = parse_fixed(params.fixed)
    if region.kind != "default":
        mesh = TetMesh(mesh.vertices, mesh.tets, select_fixed(mesh.vertices, region, mesh.fixed))
    return mesh


# ----------------------------------------------------------------------------------------------
# The command-line choice of object
# ----------------------------------------------------------------------------------------------


@dataclass
class ObjectOptions:
    """`--object` and its companions, shared by every command that takes `--shape`.

    `--shape` still names the primitive whose model is used; `--object` replaces the simulated
    object: a family (ellipsoid, capsule, blob, or a primitive), 'tissue', 'kidney', or a mesh
    file (OBJ, STL, PLY, OFF surface; .msh, .vtu, .vtk tetrahedra).
    """

    object: str | None = None
    """Family name or mesh file to simulate instead of the `--shape` primitive."""
    fixed: str | None = None
    """Pinned region: 'y<0.012' (m), 'y<10%' (of the extent), '-y' / 'bottom' (a face) or
    'vertices:0,4,9'; default the -y end."""
    mesh_units: str | None = None
    """Units of a mesh file: m (default), cm, mm, or a scale factor."""
    placement: str | None = None
    """Mesh placement: 'table' (default: resting on it, long axis +y), 'as-is', or a pose
    'x y z qw qx qy qz' applied to the file's coordinates."""

    def family(self, shape: str) -> str:
        """What is simulated: `object` when given, else the `--shape` primitive."""
        return self.object if self.object is not None else shape

    def validate(self) -> None:
        """One-line errors naming the option (without building the mesh)."""
        if self.object is not None:
            o = str(self.object)
            if o not in FAMILIES and o not in NAMED_OBJECTS:
                if not is_mesh_path(o):
                    raise _unknown_object(o)
                if not Path(o).is_file():
                    raise ValueError(f"object: mesh file {o} does not exist")
        parse_fixed(self.fixed)
        try:
            parse_scale(self.mesh_units)
            parse_placement(self.placement)
        except MeshError as exc:
            raise ValueError(str(exc)) from None

    def sample(
        self,
        shape: str,
        stiffness_kpa: int,
        inside: bool,
        rng: np.random.Generator,
        target_vertices: int = 500,
        density: float = 100.0,
    ) -> ObjectSpec:
        """The object of one episode (the same draws as `sample_object` for a primitive)."""
        return sample_object(
            self.family(shape),
            stiffness_kpa,
            inside,
            rng,
            target_vertices,
            density,
            fixed=self.fixed,
            mesh_units=self.mesh_units,
            placement=self.placement,
        )


ObjectArgs = tyro.conf.OmitArgPrefixes[ObjectOptions]
"""Type of a config's `obj` field: its options appear as `--object`, `--fixed`, ..."""


@dataclass
class ObjectType:
    """The object type a model is for: a primitive (`--shape`) and a stiffness class
    (`--stiffness`), the `<shape>_<k>kpa` of the shipped models."""

    shape: str = "box"
    """Primitive: box, cylinder or hemisphere."""
    stiffness: Annotated[int, STIFFNESS_KPA] = 5
    """Stiffness class in kPa: 1, 5 or 10 (E ~ N(1, 0.2), N(5, 1), N(10, 1) kPa)."""

    def validate(self) -> None:
        """One-line errors naming the option."""
        check_shape(self.shape)
        check_stiffness_class(self.stiffness)

    @property
    def name(self) -> str:
        """`<shape>_<k>kpa`, the name of the type's shipped models."""
        return f"{self.shape}_{int(self.stiffness)}kpa"


@dataclass
class ObjectChoice(ObjectType):
    """The object a command simulates: of the type's primitive (or `--object`) and stiffness
    class, its size drawn inside or outside the training ranges, meshed to `target_vertices`.

    Every command that simulates one object type declares it with this block (`ObjectChoiceArgs`,
    so its flags read `--shape`, `--stiffness`, `--inside`, `--target-vertices`, `--object`, ...);
    a command over several types (`evaluate generalization`) has its own tuples.
    """

    inside: bool = True
    """Sample objects from the type's training (inside) distribution, else from outside it."""
    target_vertices: Annotated[int, TARGET_VERTICES] = 500
    """Mesh resolution (vertices); docs/design.md 4 measured ~500 as the speed/accuracy default."""
    obj: ObjectArgs = field(default_factory=ObjectOptions)
    """`--object` (a family such as ellipsoid, capsule, blob, or a mesh file) replaces the
    primitive; `--fixed`, `--mesh-units`, `--placement` go with it (docs/objects.md)."""

    def validate(self) -> None:
        """One-line errors naming the option (without building the mesh)."""
        super().validate()
        self.obj.validate()

    @property
    def family(self) -> str:
        """What is simulated: `--object` when given, else the `--shape` primitive."""
        return self.obj.family(self.shape)

    def sample(self, rng: np.random.Generator, density: float = 100.0) -> ObjectSpec:
        """The object of one episode (`ObjectOptions.sample` with this block's type)."""
        return self.obj.sample(
            self.shape, self.stiffness, self.inside, rng, self.target_vertices, density
        )


ObjectTypeArgs = tyro.conf.OmitArgPrefixes[ObjectType]
"""A config's `object` field when only the type matters: `--shape`, `--stiffness`."""
ObjectChoiceArgs = tyro.conf.OmitArgPrefixes[ObjectChoice]
"""A config's `object` field: `--shape`, `--stiffness`, `--inside`, `--target-vertices`,
`--object`, `--fixed`, `--mesh-units`, `--placement`."""
