"""Two calibrated views of one object fused into one cloud."""

from __future__ import annotations

import numpy as np
import pytest

from deformernet.geometry import fuse_clouds
from deformernet.sim.objects import ObjectOptions
from deformernet.sim.scene import CameraConfig, SceneConfig, SecondCameraConfig
from deformernet.sim.world import SimWorld, WorldConfig


def test_fuse_clouds_concatenates_checked_views():
    a, b = np.zeros((3, 3)), np.ones((2, 3))
    out = fuse_clouds([a, b, np.zeros((0, 3))])
    assert out.shape == (5, 3) and np.allclose(out[3:], 1)
    bad = np.ones((2, 3))
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="camera B"):
        fuse_clouds([a, bad], ["camera A", "camera B"])
    with pytest.raises(ValueError, match="no views"):
        fuse_clouds([])


def _surface_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance (m) from each point to the nearest face of the axis-aligned box [lo, hi] (the
    resting box: it settles under gravity by well under a millimetre at 10 kPa)."""
    c, half = (lo + hi) / 2, (hi - lo) / 2
    return np.abs(half[:, None] - np.abs(points - c).T).min(axis=0)


def test_two_calibrated_views_fuse_onto_the_true_surface_within_a_millimetre():
    rng = np.random.default_rng(0)
    params = ObjectOptions().sample("box", 10, True, rng, 300)
    one = SimWorld(WorldConfig())
    two = SimWorld(WorldConfig(scene=SceneConfig(cameras=2)))
    try:
        a = one.reset(params, seed=1).raw_cloud.astype(np.float64)
        obs = two.reset(params, seed=1)
        fused = obs.raw_cloud.astype(np.float64)
        verts = obs.surface_vertices
        mirror = SimWorld(
            WorldConfig(
                scene=SceneConfig(camera=CameraConfig(position=SecondCameraConfig().position))
            )
        )
        b = mirror.reset(params, seed=1).raw_cloud.astype(np.float64)
        mirror.close()
    finally:
        one.close()
        two.close()
    assert len(fused) == len(a) + len(b)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    assert np.allclose(
        hi - lo, [params.dims[k] for k in ("width", "length", "thickness")], atol=1e-3
    )
    d = _surface_distance(fused, lo, hi)
    assert d.max() < 0.001, np.percentile(d, [50, 99, 100])
    # the second view sees the side the first cannot: the fused cloud covers both x faces
    side = params.dims["width"] / 2 - 0.002
    assert (a[:, 0] < -side).sum() < 0.2 * (fused[:, 0] < -side).sum() or (
        a[:, 0] > side
    ).sum() < 0.2 * (fused[:, 0] > side).sum()


def test_two_cameras_and_a_drawn_camera_are_refused_together():
    with pytest.raises(ValueError, match="--world.scene.cameras 2"):
        SimWorld(WorldConfig(scene=SceneConfig(cameras=2), viewpoints="envelope"))
