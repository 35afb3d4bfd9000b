"""ObjectSpec: one description for every object; old ObjectParams JSON; fixed regions; the new
families (ellipsoid, capsule, blob) inside and outside their ranges."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pytest

from deformernet.geometry.mesh import tet_quality
from deformernet.sim.objects import (
    FAMILIES,
    INSIDE_RANGES,
    NEW_FAMILIES,
    ObjectParams,
    ObjectSpec,
    build_mesh,
    is_inside,
    parse_fixed,
    sample_object,
    target_offset_range,
)


def _hash(*arrays: np.ndarray) -> str:
    m = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        m.update(str(a.dtype).encode())
        m.update(str(a.shape).encode())
        m.update(a.tobytes())
    return m.hexdigest()[:16]


# Recorded before ObjectSpec existed (sample_object(shape, k, inside, default_rng(7))): the
# primitives' meshes and Young's moduli must stay byte-identical so old datasets stay valid.
FROZEN = {
    ("box", 5, True): ("8f4604ec3f758c5c", 4109.408161242726),
    ("box", 1, False): ("759333e33686546f", 250.57862184149516),
    ("cylinder", 5, True): ("c5aac77f3c9a9ca7", 4725.862144637782),
    ("cylinder", 10, False): ("1bd4a9e7d690bac9", 12600.33256982245),
    ("hemisphere", 5, True): ("43adde806bd3680c", 5298.74553750847),
    ("hemisphere", 1, False): ("eafd0e75c569fafa", 289.72572390192255),
}


@pytest.mark.parametrize("key", sorted(FROZEN))
def test_primitives_are_byte_identical_to_before(key) -> None:
    shape, k, inside = key
    p = sample_object(shape, k, inside, np.random.default_rng(7))
    mesh = build_mesh(p)
    assert (_hash(mesh.vertices, mesh.tets, mesh.fixed), p.young) == FROZEN[key]


def test_json_round_trip_for_every_family_and_the_named_objects() -> None:
    for name in (*FAMILIES, "tissue", "kidney"):
        spec = sample_object(name, 5, True, np.random.default_rng(1))
        again = ObjectSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
        assert again == spec and type(again) is ObjectSpec
        assert again.label == name
    blob = sample_object("blob", 5, True, np.random.default_rng(1))
    assert blob.shape_seed != 0 and blob.stiffness_kpa == 5


def test_old_object_params_json_and_keywords_still_load() -> None:
    old = {
        "shape": "cylinder",
        "dims": {"radius": 0.02, "length": 0.15},
        "young": 4000.0,
        "poisson": 0.3,
        "density": 100.0,
        "target_vertices": 500,
        "stiffness_class_kpa": 5,
        "inside": True,
    }
    spec = ObjectSpec.from_dict(old)
    assert spec.family == "cylinder" and spec.stiffness_kpa == 5 and spec.fixed is None
    assert ObjectParams.from_dict(old) == spec
    legacy = ObjectParams(shape="cylinder", dims=old["dims"], young=4000.0, stiffness_class_kpa=5)
    assert isinstance(legacy, ObjectSpec) and legacy.shape == "cylinder"
    assert dataclasses.replace(legacy, young=5000.0).young == 5000.0
    assert np.array_equal(build_mesh(legacy).vertices, build_mesh(spec).vertices)
    with pytest.raises(ValueError, match="unknown field"):
        ObjectSpec.from_dict({**old, "colour": "red"})


def test_fixed_region_grammar() -> None:
    box = ObjectSpec()  # 10 x 16 x 3.5 cm
    default = build_mesh(box)
    face = build_mesh(dataclasses.replace(box, fixed="-y"))
    assert np.array_equal(np.sort(face.fixed), np.sort(default.fixed))  # the -y end face
    assert np.array_equal(face.vertices, default.vertices)
    half = build_mesh(dataclasses.replace(box, fixed="y<0.012"))
    assert (half.vertices[half.fixed, 1] < 0.012).all() and len(half.fixed) > len(default.fixed)
    frac = build_mesh(dataclasses.replace(box, fixed="y>90%"))
    assert (frac.vertices[frac.fixed, 1] >= 0.08 - 0.1 * 0.16 - 1e-9).all()
    bottom = build_mesh(dataclasses.replace(box, fixed="bottom"))
    assert np.allclose(bottom.vertices[bottom.fixed, 2], 0.0)
    picked = build_mesh(dataclasses.replace(box, fixed="vertices:0,1,2,5"))
    assert picked.fixed.tolist() == [0, 1, 2, 5]
    assert parse_fixed("z <= 0.001").below and parse_fixed("x>2%").fraction
    for bad, msg in [("y<", "cannot read"), ("q<0.1", "cannot read"), ("y<150%", "cannot read")]:
        with pytest.raises(ValueError, match=msg):
            ObjectSpec(fixed=bad)
    with pytest.raises(ValueError, match="out of range"):
        build_mesh(dataclasses.replace(box, fixed="vertices:0,1,99999"))
    with pytest.raises(ValueError, match="leave the object free"):
        build_mesh(dataclasses.replace(box, fixed="y<1.0"))


@pytest.mark.parametrize("family", NEW_FAMILIES)
def test_new_family_meshes_near_500_vertices_with_good_tets(family: str) -> None:
    for inside in (True, False):
        spec = sample_object(family, 5, inside, np.random.default_rng(3))
        ins, outs = is_inside(spec)
        assert ins if inside else outs, spec.dims
        mesh = build_mesh(spec)
        q = tet_quality(mesh.vertices, mesh.tets)
        assert 350 <= len(mesh.vertices) <= 650, len(mesh.vertices)
        assert q.n_inverted == 0 and q.n_degenerate == 0 and q.min_dihedral_deg > 0.5
        assert mesh.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)
        ext = np.ptp(mesh.vertices, axis=0)
        assert ext[1] >= ext[0] * 0.9 or family == "capsule"  # long axis along y
        y = mesh.vertices[:, 1]
        assert len(mesh.fixed) >= 3 and (y[mesh.fixed] < y.min() + 0.2 * np.ptp(y)).all()
        assert 0.01 < target_offset_range(spec) < 0.1


def test_organ_like_ellipsoid_default_is_12_by_7_by_4_cm() -> None:
    mesh = build_mesh(ObjectSpec(family="ellipsoid", dims={"length": 0.12, "width": 0.07,
                                                            "height": 0.04}))  # fmt: skip
    ext = np.ptp(mesh.vertices, axis=0)
    assert ext == pytest.approx([0.07, 0.12, 0.04], rel=0.03)
    base = mesh.vertices[:, 2] < 1e-9
    assert np.ptp(mesh.vertices[base, 1]) > 0.08  # a flat base, not a point contact


def _settle(spec: ObjectSpec) -> float:
    from deformernet.sim.world import SimWorld

    world = SimWorld()
    try:
        world.reset(spec, seed=1)  # raises SimulationDiverged on NaN / exploding velocity
        v = world.vertex_positions()
        assert np.isfinite(v).all() and v[:, 2].min() > -0.005
        return float(np.abs(world.data.qvel).max())
    finally:
        world.close()


@pytest.mark.parametrize("family", NEW_FAMILIES)
def test_new_family_settles(family: str) -> None:
    assert _settle(sample_object(family, 1, True, np.random.default_rng(5))) < 0.05


@pytest.mark.slow
@pytest.mark.parametrize("family", NEW_FAMILIES)
@pytest.mark.parametrize("kpa", (1, 5, 10))
@pytest.mark.parametrize("inside", (True, False))
def test_new_family_inside_and_outside_every_stiffness_settles(family, kpa, inside) -> None:
    spec = sample_object(family, kpa, inside, np.random.default_rng(kpa * 10 + inside))
    ins, outs = is_inside(spec)
    assert ins if inside else outs
    assert all(k in INSIDE_RANGES[family] for k in spec.dims)
    assert _settle(spec) < 0.05
