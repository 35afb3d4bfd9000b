import numpy as np
import pytest
from scipy.spatial import cKDTree

from deformernet.geometry import chamfer_mm, chamfer_paper, farthest_point_sample, resample_cloud
from deformernet.geometry.surface import distance_to_surface


def test_fps_covers_the_cloud_better_than_random():
    rng = np.random.default_rng(0)
    pts = rng.random((5000, 3))
    idx = farthest_point_sample(pts, 256)
    assert len(np.unique(idx)) == 256
    cover_fps = cKDTree(pts[idx]).query(pts)[0].max()
    cover_rand = cKDTree(pts[rng.choice(5000, 256, replace=False)]).query(pts)[0].max()
    assert cover_fps < 0.7 * cover_rand
    np.testing.assert_array_equal(idx, farthest_point_sample(pts, 256))


def test_resample_pads_small_clouds_to_exact_size():
    pts = np.random.default_rng(1).random((100, 3))
    out = resample_cloud(pts, 1024)
    assert out.shape == (1024, 3) and out.dtype == np.float32
    assert set(map(tuple, out)) <= set(map(tuple, pts.astype(np.float32)))


def test_chamfer_paper_is_32_times_rms_on_1024_points():
    rng = np.random.default_rng(2)
    a = rng.random((1024, 3))
    b = a + rng.normal(0, 1e-3, a.shape)
    d = cKDTree(b).query(a)[0]
    assert chamfer_paper(a, b) == pytest.approx(32 * np.sqrt(np.mean(d**2)))
    assert chamfer_paper(a, a) == 0.0


def test_chamfer_mm_is_symmetric_and_in_millimetres():
    a = np.zeros((10, 3))
    b = a + np.array([0.0, 0.0, 0.002])  # 2 mm apart
    assert chamfer_mm(a, b) == pytest.approx(2.0)
    rng = np.random.default_rng(3)
    x, y = rng.random((50, 3)), rng.random((80, 3))
    assert chamfer_mm(x, y) == pytest.approx(chamfer_mm(y, x))
    # chamfer_paper is one-directional
    assert chamfer_paper(x, y) != pytest.approx(chamfer_paper(y, x))


@pytest.mark.parametrize(
    "cloud, message",
    [
        (np.zeros((0, 3)), "0 points"),
        (np.zeros((5, 2)), r"shape \(5, 2\)"),
        (np.array([[0.0, np.nan, 0.0]]), "NaN"),
        ("abc", "cannot be read"),
    ],
)
def test_metrics_validate_input(cloud, message):
    with pytest.raises(ValueError, match=message):
        chamfer_mm(cloud, np.zeros((3, 3)))
    with pytest.raises(ValueError, match=message):
        chamfer_paper(np.zeros((3, 3)), cloud)
    with pytest.raises(ValueError, match=message):
        farthest_point_sample(cloud, 4)


def test_distance_to_surface_of_a_triangle():
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    d = distance_to_surface(np.array([[0.2, 0.2, 0.5], [2.0, 0.0, 0.0]]), verts, [[0, 1, 2]])
    np.testing.assert_allclose(d, [0.5, 1.0], atol=1e-6)


def test_resample_equals_indexing_by_fps():
    pts = np.random.default_rng(5).random((3000, 3))
    np.testing.assert_array_equal(
        resample_cloud(pts, 512), pts[farthest_point_sample(pts, 512)].astype(np.float32)
    )
