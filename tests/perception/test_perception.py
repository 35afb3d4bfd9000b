"""Segmentation of raw scene clouds: table plane, height band, dark clamp, outliers, clusters."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deformernet.perception import SegmentationConfig, fit_table_plane, segment_object

TABLE, OBJECT, CLAMP, OUTLIER = 0, 1, 2, 3
CAMERA = np.array([0.3, -0.3, 0.4])


def _grid(a0, a1, b0, b1, step):
    a, b = np.meshgrid(np.arange(a0, a1, step), np.arange(b0, b1, step), indexing="ij")
    return a.ravel(), b.ravel()


def synthetic_scene(seed=0, n_outliers=200):
    """A camera-frame cloud: grey table, an orange box (top + two visible sides) whose end lies
    under a black clamp that touches it, and uniform outliers. Returns points, colours, labels."""
    rng = np.random.default_rng(seed)
    parts, cols, labels = [], [], []

    def add(p, rgb, label, noise):
        parts.append(p + rng.normal(0, noise, p.shape))
        cols.append(np.clip(rgb + rng.normal(0, 0.03, p.shape), 0, 1))
        labels.append(np.full(len(p), label))

    x, y = _grid(-0.25, 0.25, -0.25, 0.25, 0.004)
    add(np.stack([x, y, 0 * x], 1), np.array([0.7, 0.7, 0.68]), TABLE, 0.001)
    x, y = _grid(-0.06, 0.06, -0.07, 0.08, 0.0025)
    y2, z2 = _grid(-0.07, 0.08, 0.0, 0.04, 0.0025)
    x3, z3 = _grid(-0.06, 0.06, 0.0, 0.04, 0.0025)
    box = np.concatenate(
        [
            np.stack([x, y, np.full_like(x, 0.04)], 1),
            np.stack([np.full_like(y2, 0.06), y2, z2], 1),
            np.stack([x3, np.full_like(x3, 0.08), z3], 1),
        ]
    )
    add(box, np.array([0.85, 0.55, 0.35]), OBJECT, 0.0005)
    x, y = _grid(-0.075, 0.075, -0.10, -0.07, 0.0025)
    x4, z4 = _grid(-0.075, 0.075, 0.0, 0.05, 0.0025)
    front = np.stack([x4, np.full_like(x4, -0.07), z4], 1)
    front = front[(np.abs(front[:, 0]) > 0.06) | (front[:, 2] > 0.04)]
    clamp = np.concatenate([np.stack([x, y, np.full_like(x, 0.05)], 1), front])
    add(clamp, np.array([0.08, 0.08, 0.09]), CLAMP, 0.0005)
    parts.append(rng.uniform([-0.25, -0.25, 0.0], [0.25, 0.25, 0.3], (n_outliers, 3)))
    cols.append(rng.uniform(0, 1, (n_outliers, 3)))
    labels.append(np.full(n_outliers, OUTLIER))
    pts, col, lab = np.concatenate(parts), np.concatenate(cols), np.concatenate(labels)
    height = pts[:, 2].copy()
    rot = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()  # into a tilted camera frame
    perm = rng.permutation(len(pts))
    return ((pts - CAMERA) @ rot.T)[perm], col[perm], lab[perm], height[perm]


def _precision_recall(result, labels, height, min_height):
    kept = np.zeros(len(labels), bool)
    kept[result.indices] = True
    # Reference: the object's points above the table margin, which the simulator's own object
    # clouds also drop (CameraConfig.table_margin, 5 mm) and the segmentation is set to remove.
    truth = (labels == OBJECT) & (height >= min_height)
    tp = (kept & truth).sum()
    return (
        tp / kept.sum(),
        tp / truth.sum(),
        (kept & (labels == OBJECT)).sum() / (labels == OBJECT).sum(),
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_segmentation_recovers_the_object_from_a_cluttered_scene(seed):
    pts, col, lab, height = synthetic_scene(seed)
    cfg = SegmentationConfig(min_intensity=0.25)
    res = segment_object(pts, col, cfg)
    precision, recall, recall_all = _precision_recall(res, lab, height, cfg.min_height)
    assert precision >= 0.95 and recall >= 0.95, (precision, recall, res.summary())
    assert recall_all >= 0.9  # including the bottom 5 mm of the sides that the band drops
    # Every step is reported, and the counts add up.
    assert list(res.removed) == [
        "invalid",
        "table",
        "below_table",
        "above_band",
        "dark",
        "outliers",
        "clusters",
    ]
    assert sum(res.removed.values()) + len(res.points) == len(pts) == res.n_input
    assert res.removed["table"] > 0.9 * (lab == TABLE).sum()
    kept_labels = lab[res.indices]
    assert (kept_labels == CLAMP).sum() == 0 and (kept_labels == OUTLIER).sum() <= 2
    assert res.removed["dark"] >= 0.9 * (lab == CLAMP).sum()
    assert res.skipped == ["crop", "grey"]
    np.testing.assert_array_equal(res.points, pts[res.indices])
    np.testing.assert_array_equal(res.colors, col[res.indices])
    # Same input, same output (RANSAC is seeded).
    again = segment_object(pts, col, cfg)
    np.testing.assert_array_equal(again.indices, res.indices)


def test_without_the_intensity_filter_the_touching_clamp_stays():
    pts, col, lab, height = synthetic_scene(0)
    res = segment_object(pts, None, SegmentationConfig())
    precision, recall, _ = _precision_recall(res, lab, height, 0.005)
    assert recall >= 0.95
    assert precision < 0.9  # clamp and object are one cluster; colour is what separates them
    assert "dark (no colors)" in res.skipped


def test_table_normal_points_to_the_camera():
    pts, _, lab, _ = synthetic_scene(0)
    plane, inliers = fit_table_plane(pts, SegmentationConfig())
    # The camera is the origin of the cloud's frame; it is 0.4 m above the table.
    assert plane[3] == pytest.approx(0.4, abs=0.003)
    # Inliers: the table, plus the lowest 3 mm of the box and clamp sides that touch it.
    assert (lab[inliers] == TABLE).mean() > 0.98
    assert (lab[inliers] == TABLE).sum() > 0.98 * (lab == TABLE).sum()
    flipped, _ = fit_table_plane(pts, SegmentationConfig(up=tuple(-plane[:3])))
    np.testing.assert_allclose(flipped, -plane)


def test_crop_and_errors_name_the_step():
    pts, col, _, _ = synthetic_scene(0)
    res = segment_object(pts, col, SegmentationConfig(crop_min=(-1, -1, -1), crop_max=(1, 1, 1)))
    assert res.removed["crop"] == 0
    with pytest.raises(ValueError, match="after 'crop'"):
        segment_object(pts, col, SegmentationConfig(crop_min=(5, 5, 5), crop_max=(6, 6, 6)))
    with pytest.raises(ValueError, match="after 'table plane and height band'"):
        segment_object(pts, col, SegmentationConfig(max_height=0.3, min_height=0.29))
    with pytest.raises(ValueError, match=r"colors: expected \(\d+, 3\)"):
        segment_object(pts, col[:10])
    with pytest.raises(ValueError, match="max_height"):
        segment_object(pts, None, SegmentationConfig(min_height=0.5))
    with pytest.raises(ValueError, match=r"cloud: expected an \(N, 3\)"):
        segment_object(np.zeros((10, 2)))


def test_simulated_rgbd_scene_segments_like_the_mask():
    """The simulator as a raw RGB-D sensor: segmentation agrees with the render's object mask."""
    from deformernet.perception.sim_scene import sim_segmentation_config
    from deformernet.sim.objects import ObjectParams
    from deformernet.sim.scene_cloud import scene_cloud
    from deformernet.sim.world import SimWorld, WorldConfig

    world = SimWorld(WorldConfig(settle_time=0.3))
    try:
        world.reset(ObjectParams(target_vertices=150), seed=1)
        world.grasp(world.sample_manipulation_point(np.random.default_rng(0)))
        world.move_tool(np.array([0.0, 0.02, 0.04]))
        data, is_object = scene_cloud(world)
        res = segment_object(data.points, data.colors, sim_segmentation_config())
    finally:
        world.close()
    kept = np.zeros(len(is_object), bool)
    kept[res.indices] = True
    truth = is_object & (data.points[:, 2] > 0.005)
    assert (kept & truth).sum() / kept.sum() >= 0.95
    assert (kept & truth).sum() / truth.sum() >= 0.95
    assert res.removed["table"] > 0.5 * len(data.points)
