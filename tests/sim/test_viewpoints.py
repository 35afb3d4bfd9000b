"""The camera envelope: seeded draws inside (or beyond) its bounds; views that see the object."""

from __future__ import annotations

import numpy as np
import pytest

from deformernet.sim.objects import ObjectOptions
from deformernet.sim.scene import CAMERA_PRESETS
from deformernet.sim.viewpoints import CameraEnvelope, degenerate_reason, sample_viewpoint
from deformernet.sim.world import SimWorld, WorldConfig

CENTRE = np.array([0.0, 0.05, 0.01])


def _draws(env: CameraEnvelope, n: int, beyond: bool = False) -> list:
    return [
        sample_viewpoint(env, CENTRE, np.random.default_rng(s), beyond=beyond) for s in range(n)
    ]


def test_same_seed_same_viewpoint_and_different_seeds_differ():
    env = CameraEnvelope()
    a = sample_viewpoint(env, CENTRE, np.random.default_rng(3))
    b = sample_viewpoint(env, CENTRE, np.random.default_rng(3))
    c = sample_viewpoint(env, CENTRE, np.random.default_rng(4))
    assert a == b
    assert a != c


def test_draws_stay_inside_the_envelope():
    env = CameraEnvelope()
    kinds = set()
    for v in _draws(env, 300):
        assert env.azimuth_deg[0] <= v.azimuth_deg <= env.azimuth_deg[1]
        assert env.elevation_deg[0] <= v.elevation_deg <= env.elevation_deg[1]
        assert env.distance[0] <= v.distance <= env.distance[1]
        assert env.roll_deg[0] <= v.roll_deg <= env.roll_deg[1]
        off = np.asarray(v.target) - CENTRE
        assert np.all(np.abs(off[:2]) <= env.target_offset_mm / 1000 + 1e-12) and off[2] == 0
        # the position is where the angles and the distance say
        rel = np.asarray(v.position) - np.asarray(v.target)
        assert np.linalg.norm(rel) == pytest.approx(v.distance)
        assert np.degrees(np.arcsin(rel[2] / v.distance)) == pytest.approx(v.elevation_deg)
        assert v.width <= 640 and v.height <= 480
        if v.intrinsics == "fovy":
            assert env.fovy_deg[0] <= v.fovy <= env.fovy_deg[1]
            assert env.plain_size[0] <= v.width == v.height <= env.plain_size[1]
        else:
            p = CAMERA_PRESETS[v.intrinsics]
            assert v.fovy == p["vfov"]
            scale = v.height / p["height"]
            assert env.preset_scale[0] - 0.01 <= scale <= env.preset_scale[1] + 0.01
        kinds.add(v.intrinsics)
    assert kinds == {"fovy", *CAMERA_PRESETS}


def test_beyond_draws_leave_the_envelope():
    env = CameraEnvelope()
    for v in _draws(env, 200, beyond=True):
        outside = (
            not env.elevation_deg[0] <= v.elevation_deg <= env.elevation_deg[1]
            or not env.distance[0] <= v.distance <= env.distance[1]
            or (v.intrinsics == "fovy" and not env.fovy_deg[0] <= v.fovy <= env.fovy_deg[1])
        )
        assert outside


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("elevation_deg", (70.0, 30.0)),
        ("distance", (0.0, 0.5)),
        ("roll_deg", (float("nan"), 0.0)),
        ("presets", ("kinect-9000",)),
        ("min_object_pixels", 0),
        ("plain_size", (8, 4000)),
    ],
)
def test_bad_envelope_is_refused_naming_the_field(field, value):
    env = CameraEnvelope(**{field: value})
    with pytest.raises(ValueError, match=f"camera_envelope.{field}"):
        env.validate()


def test_degenerate_reason():
    env = CameraEnvelope(min_object_pixels=100, min_visible_length=0.5)
    cloud = np.zeros((200, 3))
    cloud[:, 1] = np.linspace(0, 0.1, 200)
    assert degenerate_reason(env, 150, cloud, 0.15) is None
    assert "object pixels" in degenerate_reason(env, 50, cloud, 0.15)
    assert "along y" in degenerate_reason(env, 150, cloud, 0.3)


def test_world_views_see_the_object_and_degenerate_draws_are_redrawn_and_counted():
    env = CameraEnvelope(min_object_pixels=2500)
    world = SimWorld(WorldConfig(viewpoints="envelope", envelope=env))
    params = ObjectOptions().sample("box", 5, True, np.random.default_rng(0), 300)
    redraws = 0
    try:
        for seed in range(6):
            obs = world.reset(params, seed=seed)
            vp = world.viewpoint
            assert vp is not None
            assert int(obs.mask.sum()) >= 0.8 * env.min_object_pixels  # settled, still seen
            assert obs.organized.shape[:2] == (vp.height, vp.width)
            # the draws the world rejected are the ones the sampler made before the kept one
            redraws += len(world.viewpoint_redraws)
            assert all("object pixels" in r or "along y" in r for r in world.viewpoint_redraws)
        assert redraws >= 1  # 2500 pixels: some of the far, low-resolution draws are refused
        again = world.reset(params, seed=5)
        assert world.viewpoint == vp and np.allclose(again.cloud, obs.cloud)
        with pytest.raises(RuntimeError, match="camera_envelope: 2 draws"):
            world.config.envelope = CameraEnvelope(min_object_pixels=10**7, max_draws=2)
            world.reset(params, seed=0)
    finally:
        world.close()
