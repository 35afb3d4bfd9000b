"""Speed-ups of the world: one render pass, skipped no-op controller steps, opt-in fast modes."""

import numpy as np
import pytest

from deformernet.data.config import GenerateConfig, config_differences, data_fields
from deformernet.geometry import resample_cloud
from deformernet.sim.objects import ObjectParams
from deformernet.sim.world import SimWorld, WorldConfig
from tests.sim.dh_reference import dh_kinematics

BOX = {"width": 0.08, "length": 0.18, "thickness": 0.03}
PARAMS = ObjectParams(dims=BOX, young=5000.0, target_vertices=150)


def run_move(cfg: WorldConfig, delta=(0.0, 0.02, 0.04)):
    w = SimWorld(cfg)
    try:
        w.reset(PARAMS, seed=0)
        surf = w.surface_positions()
        target = np.array([0.0, surf[:, 1].max() - 0.01, surf[:, 2].max()])
        w.grasp(surf[np.argmin(np.linalg.norm(surf - target, axis=1))])
        res = w.move_tool(np.array(delta))
        return res, w.tool_position(), w.surface_positions(), w.q.copy(), w.psm
    finally:
        w.close()


@pytest.fixture(scope="module")
def legacy_run():
    """The move on the generic DH kinematics (the reference of the closed form)."""
    with dh_kinematics():
        return run_move(WorldConfig())


def test_single_pass_render_equals_the_two_renders():
    w = SimWorld()
    try:
        w.reset(PARAMS, seed=0)
        d = w.data
        two = w.camera.render_depth_and_segmentation(d, single_pass=False)
        one = w.camera.render_depth_and_segmentation(d)
        assert one[0].dtype == two[0].dtype and one[1].dtype == two[1].dtype
        np.testing.assert_array_equal(one[0], two[0])
        np.testing.assert_array_equal(one[1], two[1])
        a, b = w.camera.capture(d, single_pass=False), w.camera.capture(d)
        for key in ("depth", "mask", "points"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        assert b.mask.sum() > 100
    finally:
        w.close()


def test_closed_form_world_moves_like_the_legacy_one(legacy_run):
    res, tool, surf, q, _ = run_move(WorldConfig())
    l_res, l_tool, l_surf, l_q, _ = legacy_run
    assert res.reached and l_res.reached
    assert res.time == pytest.approx(l_res.time)
    np.testing.assert_allclose(tool, l_tool, atol=1e-12)
    np.testing.assert_allclose(q, l_q, atol=1e-12)
    # Only float64 rounding differs in the tool pose; the soft body carries it to microns.
    assert np.abs(surf - l_surf).max() < 1e-4


def test_control_period_reaches_the_target_within_limits(legacy_run):
    res, tool, surf, q, psm = run_move(WorldConfig(control_period=0.02))
    l_res, l_tool, l_surf, _, _ = legacy_run
    assert res.reached
    assert np.all(np.abs(res.error) <= 0.003 + 1e-12)
    assert np.all(q >= psm.lower) and np.all(q <= psm.upper)
    assert abs(res.time - l_res.time) < 0.1
    assert np.abs(surf - l_surf).max() < 2e-3


def test_hold_until_still_ends_early_with_the_same_shape(legacy_run):
    res, tool, surf, _, _ = run_move(WorldConfig(hold_until_still=True))
    l_res, l_tool, l_surf, _, _ = legacy_run
    assert res.reached
    assert res.time < l_res.time - 0.1  # the 0.5 s hold was cut short
    np.testing.assert_allclose(tool, l_tool, atol=1e-12)
    assert np.abs(surf - l_surf).max() < 1e-3


def test_new_world_fields_keep_old_datasets_resumable(tmp_path):
    new = data_fields(GenerateConfig(out=tmp_path).resolved())
    old = dict(new, world=dict(new["world"]))
    for key in ("hold_until_still", "control_period"):
        old["world"].pop(key)
    assert config_differences(old, new) == []
    # Turning a data-changing fast mode on is a difference: resume refuses, naming the field.
    fast = GenerateConfig(out=tmp_path, world=WorldConfig(hold_until_still=True)).resolved()
    diff = config_differences(old, data_fields(fast))
    assert diff == ["world.hold_until_still: '<absent>' -> True"]


@pytest.mark.parametrize("bad", [0.0, -0.01, float("nan")])
def test_bad_control_period_fails_clearly(bad):
    with pytest.raises(ValueError, match="control_period"):
        SimWorld(WorldConfig(control_period=bad))


def test_observation_samples_its_cloud_on_demand_exactly_as_before():
    w = SimWorld()
    try:
        w.reset(PARAMS, seed=0)
        obs = w.observe()
        assert obs._cloud is None  # nothing sampled until asked
        expected = resample_cloud(w.camera.capture(w.data).cloud, w.config.cloud_points)
        np.testing.assert_array_equal(obs.cloud, expected)
        assert obs.cloud is obs.cloud and obs.cloud.dtype == np.float32
    finally:
        w.close()


def _open3d_fps(pts: np.ndarray, n: int, start: int) -> np.ndarray:
    """open3d's FPS itself (the reference `farthest_point_sample` reproduces)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return np.asarray(pcd.farthest_point_down_sample(n, start).points)


def _fps_clouds():
    rng = np.random.default_rng(7)
    grid = np.stack(np.meshgrid(np.arange(14), np.arange(14), indexing="ij"), -1).reshape(-1, 2)
    for i in range(6):
        # A regular grid: many exactly and nearly equal distances (tie-breaks, rounding order).
        yield rng.permutation(np.c_[grid * 0.01 + 0.3, np.full(len(grid), 0.1 * i)])
        yield rng.normal(size=(int(rng.integers(1100, 5000)), 3)) * rng.uniform(0.01, 1.0)
        yield rng.uniform(size=(1500, 3)) * [0.1, 0.2, 0.0]  # planar
        yield np.round(rng.normal(size=(1800, 3)) * 0.05, 2)  # exact duplicate points
        yield np.repeat(rng.normal(size=(300, 3)), 5, axis=0)  # fewer distinct points than n


def test_fps_is_open3d_exactly():
    """Same points, same (ascending) order as open3d, for any start; indices are open3d's own
    wherever the cloud has no duplicate points (else any duplicate's index is as good)."""
    from scipy.spatial import cKDTree

    from deformernet.geometry import farthest_point_sample

    w = SimWorld()
    try:
        w.reset(PARAMS, seed=0)
        clouds = [w.camera.capture(w.data).cloud, *_fps_clouds()]
    finally:
        w.close()
    rng = np.random.default_rng(0)
    for pts in clouds:
        for n in (1024, 512, 100):
            if len(pts) <= n:
                continue
            for start in (0, int(rng.integers(len(pts)))):
                ref = _open3d_fps(pts, n, start)  # fewer than n only if duplicates ran out
                out, idx = resample_cloud(pts, n, start), farthest_point_sample(pts, n, start)
                assert len(out) == len(idx) == n  # padded by repetition past open3d's points
                np.testing.assert_array_equal(out[: len(ref)], ref.astype(np.float32))
                np.testing.assert_array_equal(pts[idx[: len(ref)]], ref)
                if len(np.unique(pts, axis=0)) == len(pts):
                    np.testing.assert_array_equal(idx, cKDTree(pts).query(ref, k=1)[1])
