"""The depth-sensor noise model: off = exactly clean, on = the configured size, seeded."""

import numpy as np
import pytest

from deformernet.sim.noise import (
    DepthNoise,
    DepthNoiseConfig,
    apply_depth_noise,
    depth_sigma,
)
from deformernet.sim.objects import ObjectParams
from deformernet.sim.scene import CameraConfig, SceneConfig
from deformernet.sim.world import SimWorld, WorldConfig


def _world(noise=None, seed=3):
    cfg = WorldConfig(scene=SceneConfig(camera=CameraConfig(noise=noise)), settle_time=0.2)
    w = SimWorld(cfg)
    w.reset(ObjectParams(target_vertices=150), seed=seed)
    return w


@pytest.fixture(scope="module")
def world():
    w = _world()
    yield w
    w.close()


def _capture(world, noise):
    world.camera.noise = noise
    world.update_positions()
    return world.camera.capture(world.data)


def test_zero_noise_gives_exactly_the_clean_cloud(world):
    clean = world.observe()
    w0 = _world(DepthNoiseConfig(sigma0_mm=0.0, dropout=0.0))
    try:
        assert w0.camera.noise is not None
        zero = w0.observe()
    finally:
        w0.close()
    np.testing.assert_array_equal(zero.raw_cloud, clean.raw_cloud)
    np.testing.assert_array_equal(zero.cloud, clean.cloud)
    d = np.random.default_rng(0).random((8, 8))
    m = d > 0.5
    out_d, out_m = apply_depth_noise(d, m, DepthNoiseConfig(), np.random.default_rng(0))
    assert out_d is d and out_m is m


def test_axial_noise_has_the_configured_sigma(world):
    clean = _capture(world, None)
    cfg = DepthNoiseConfig(sigma0_mm=2.0, z0_m=0.5)
    noisy = _capture(world, DepthNoise(cfg, seed=1))
    both = clean.mask & noisy.mask
    assert both.sum() > 0.98 * clean.mask.sum()  # no dropout: only the table margin cut differs
    expected = depth_sigma(clean.depth[both], cfg)
    ratio = (noisy.depth[both] - clean.depth[both]) / expected
    assert abs(ratio.mean()) < 0.1
    assert 0.9 < ratio.std() < 1.1
    # The points move along their rays by that much (ray length ~1-1.2 at this field of view).
    disp = np.linalg.norm(noisy.points[both] - clean.points[both], axis=1)
    rms, want = np.sqrt((disp**2).mean()), np.sqrt((expected**2).mean())
    assert want < rms < 1.3 * want
    assert 1e-4 < want < 3e-3  # sanity: about a millimetre at ~0.4 m


def test_dropout_flying_pixels_and_extrinsic_error(world):
    clean = _capture(world, None)
    n = clean.mask.sum()
    drop = _capture(world, DepthNoise(DepthNoiseConfig(dropout=0.3), seed=2))
    assert drop.mask.sum() == pytest.approx(0.7 * n, rel=0.06)
    assert not (drop.mask & ~clean.mask).any()
    np.testing.assert_array_equal(drop.points[drop.mask], clean.points[drop.mask])
    # Flying pixels: only on the silhouette, pushed away from the camera, never closer.
    fly = _capture(world, DepthNoise(DepthNoiseConfig(flying_pixel_prob=1.0), seed=2))
    changed = fly.depth != clean.depth
    on_object = changed & clean.mask
    assert 0.01 * n < on_object.sum() < 0.2 * n
    assert (fly.depth[changed] > clean.depth[changed]).all()
    # A flying pixel is a near-side pixel of a jump: a 4-neighbour lies > 1 cm farther.
    pad = np.pad(clean.depth, 1, mode="edge")
    far_nb = np.max([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]], axis=0)
    assert (far_nb[changed] - clean.depth[changed] > 0.01).all()
    # Extrinsic error: one rigid transform for the whole episode.
    cfg = DepthNoiseConfig(extrinsic_rotation_deg=1.0, extrinsic_translation_mm=2.0)
    noise = DepthNoise(cfg, seed=4)
    a = _capture(world, noise)
    b = _capture(world, noise)
    np.testing.assert_array_equal(a.points, b.points)
    both = a.mask & clean.mask
    rot, t = noise.extrinsic_rotation, noise.extrinsic_translation
    cam = world.data.cam_xpos[world.scene.camera_id]
    np.testing.assert_allclose(
        a.points[both], (clean.points[both] - cam) @ rot.T + cam + t, atol=1e-9
    )
    angle = np.degrees(np.arccos((np.trace(rot) - 1) / 2))
    assert 0 < angle < 4 and 0 < np.linalg.norm(t) < 0.012
    noise.reset(5)
    assert not np.allclose(noise.extrinsic_translation, t)


def test_same_seed_same_noisy_cloud_through_world_reset():
    cfg = DepthNoiseConfig(
        sigma0_mm=1.5,
        dropout=0.1,
        flying_pixel_prob=0.3,
        extrinsic_rotation_deg=0.3,
        extrinsic_translation_mm=1.0,
    )
    w = _world(cfg, seed=11)
    try:
        first = w.observe().raw_cloud
        w.reset(ObjectParams(target_vertices=150), seed=11)
        again = w.observe().raw_cloud
        w.reset(ObjectParams(target_vertices=150), seed=12)
        other = w.observe().raw_cloud
    finally:
        w.close()
    np.testing.assert_array_equal(first, again)
    assert other.shape != first.shape or not np.array_equal(other, first)


def test_bad_noise_settings_are_refused():
    with pytest.raises(ValueError, match="noise.dropout: must be in"):
        DepthNoise(DepthNoiseConfig(dropout=1.5))
    with pytest.raises(ValueError, match="noise.sigma0_mm"):
        DepthNoiseConfig(sigma0_mm=-1).validate()
    with pytest.raises(ValueError, match="differ in shape"):
        apply_depth_noise(
            np.ones((2, 2)),
            np.ones((3, 3), bool),
            DepthNoiseConfig(dropout=0.1),
            np.random.default_rng(),
        )


def test_robustness_knobs_not_given_mean_zero():
    from deformernet.evaluation.robustness import SCALES, RobustnessConfig, noise_levels

    levels = noise_levels(RobustnessConfig(sigmas_mm=(0.0, 2.0), dropouts=(0.0, 0.1)))
    assert [lv.sigma0_mm for lv in levels] == [0.0, 2.0]
    assert [lv.dropout for lv in levels] == [0.0, 0.1]
    for lv in levels:  # not the preset's harshest flying pixels and extrinsic error
        assert lv.flying_pixel_prob == 0.0
        assert lv.extrinsic_rotation_deg == 0.0 and lv.extrinsic_translation_mm == 0.0
    one = noise_levels(RobustnessConfig(dropouts=(0.2,)))
    assert len(one) == 1 and one[0].dropout == 0.2 and one[0].sigma0_mm == 0.0
    preset = noise_levels(RobustnessConfig())  # nothing given: the preset, level by level
    expected = [row[2] for row in SCALES["default"]["levels"]]
    assert [lv.flying_pixel_prob for lv in preset] == expected
    with pytest.raises(ValueError, match="sigmas_mm: give 1 or 3 values"):
        noise_levels(RobustnessConfig(sigmas_mm=(0.0, 2.0), dropouts=(0.0, 0.1, 0.2)))
