import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deformernet.sim.objects import (
    INSIDE_RANGES,
    SHAPES,
    STIFFNESS_CLASSES_KPA,
    ObjectParams,
    build_mesh,
    is_inside,
    sample_object,
)


@settings(max_examples=60, deadline=None)
@given(
    shape=st.sampled_from(SHAPES),
    kpa=st.sampled_from(sorted(STIFFNESS_CLASSES_KPA)),
    seed=st.integers(0, 2**31 - 1),
)
def test_inside_and_outside_sampling_stay_in_their_ranges(shape, kpa, seed):
    rng = np.random.default_rng(seed)
    mean, sd = STIFFNESS_CLASSES_KPA[kpa]
    p_in = sample_object(shape, kpa, True, rng)
    all_in, _ = is_inside(p_in)
    assert all_in, p_in.dims
    assert abs(p_in.young / 1000 - mean) <= 2 * sd + 1e-9
    p_out = sample_object(shape, kpa, False, rng)
    _, all_out = is_inside(p_out)
    assert all_out, p_out.dims
    dev = abs(p_out.young / 1000 - mean) / sd
    assert 2 - 1e-9 <= dev <= 4 + 1e-9 and p_out.young > 0
    if shape == "box":
        assert p_in.dims["length"] >= p_in.dims["width"]
        assert p_out.dims["length"] >= p_out.dims["width"]


def test_inside_ranges_are_the_papers():
    assert INSIDE_RANGES["box"]["width"] == (0.07, 0.14)
    assert INSIDE_RANGES["cylinder"]["radius"] == (0.015, 0.03)
    assert INSIDE_RANGES["hemisphere"]["radius"] == (0.10, 0.15)


def test_object_params_json_round_trip():
    p = sample_object("cylinder", 10, False, np.random.default_rng(3))
    q = ObjectParams.from_dict(json.loads(json.dumps(p.to_dict())))
    assert q == p


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"shape": "cube"}, "unknown object type 'cube'"),
        ({"young": 0.0}, "young"),
        ({"young": -5.0}, "young"),
        ({"dims": {"width": 0.1, "length": -0.1, "thickness": 0.03}}, "dims.length"),
        ({"dims": {"width": 0.1, "length": 0.0, "thickness": 0.03}}, "dims.length"),
        ({"dims": {"width": 0.1, "length": 0.2}}, "missing"),
        ({"dims": {"width": float("nan"), "length": 0.2, "thickness": 0.03}}, "dims.width"),
    ],
)
def test_bad_object_params_fail_naming_the_value(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ObjectParams(**kwargs)


def test_unknown_stiffness_class():
    with pytest.raises(ValueError, match="stiffness"):
        sample_object("box", 7, True, np.random.default_rng(0))


@pytest.mark.parametrize("shape", SHAPES)
def test_meshes_are_valid_tet_meshes(shape):
    p = sample_object(shape, 5, True, np.random.default_rng(1))
    mesh = build_mesh(p)
    assert 0.7 * p.target_vertices <= len(mesh.vertices) <= 1.3 * p.target_vertices
    vol = mesh.volumes()
    assert (vol > 0).all()
    d = p.dims
    expected = {
        "box": d.get("width", 0) * d.get("length", 0) * d.get("thickness", 0),
        "cylinder": np.pi * d.get("radius", 0) ** 2 * d.get("length", 0),
        "hemisphere": np.pi * (d.get("radius", 0) / 2) ** 2 * (2.5 * d.get("radius", 0)) / 3,
    }[shape]
    assert vol.sum() == pytest.approx(expected, rel=0.06)
    assert mesh.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert len(mesh.fixed) >= 3
    # Fixed side is the -y end.
    assert mesh.vertices[mesh.fixed, 1].max() < mesh.vertices[:, 1].min() + 0.3 * np.ptp(
        mesh.vertices[:, 1]
    )
    # Lumped masses add up to density x volume.
    assert mesh.lumped_masses(p.density).sum() == pytest.approx(p.density * vol.sum())
