"""Goal inference from a plane and the retraction loop's logic, without the simulator."""

import numpy as np
import pytest

from deformernet.control.retraction import (
    PLANE_FAMILIES,
    Plane,
    Retraction,
    RetractionConfig,
    check_plane,
    infer_goal,
    sample_plane,
)
from deformernet.control.servo import ServoConfig


def sheet(tilt_deg: float = 0.0, noise: float = 2e-4, seed: int = 0) -> np.ndarray:
    """A flat 15 x 20 cm sheet at z = 1.5 cm (y from -0.08 to 0.12), optionally tilted about x."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(-0.075, 0.075, 31), np.linspace(-0.08, 0.12, 41))
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.015)], axis=1)
    pts[:, 2] += rng.normal(0.0, noise, len(pts))
    a = np.radians(tilt_deg)
    rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    c = np.array([0.0, 0.02, 0.015])
    return (pts - c) @ rot.T + c


def check_rotation_is_minimal(inf) -> None:
    """Closed form: axis = n_fit x n_t / |.|, angle = acos(n_fit . n_t), R n_fit = n_t, and R
    turns by exactly that angle (no rotation taking n_fit to n_t turns by less)."""
    n_fit, n_t = inf.fitted_normal, inf.target_plane.n
    cross = np.cross(n_fit, n_t)
    np.testing.assert_allclose(inf.axis, cross / np.linalg.norm(cross), atol=1e-12)
    assert inf.angle == pytest.approx(np.arccos(np.clip(n_fit @ n_t, -1, 1)), abs=1e-12)
    r = inf.rotation
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(r @ n_fit, n_t, atol=1e-9)
    np.testing.assert_allclose(r @ inf.axis, inf.axis, atol=1e-12)  # the axis stays put
    turned = np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1, 1))
    assert turned == pytest.approx(np.arccos(np.clip(n_fit @ n_t, -1, 1)), abs=1e-7)
    # The pivot is on both planes and is the projection of the failed points' centroid there.
    p = inf.pivot
    assert n_fit @ p + inf.fitted_d == pytest.approx(0.0, abs=1e-12)
    assert inf.target_plane.signed_distance(p) == pytest.approx(0.0, abs=1e-12)


def check_goal(cloud: np.ndarray, plane: Plane, inf) -> None:
    target = plane.offset(0.03)
    passed = target.signed_distance(cloud) > 0
    np.testing.assert_array_equal(inf.passed, passed)
    assert inf.goal.shape == cloud.shape
    # Already-passing points are kept bit for bit; every goal point is on the goal side.
    np.testing.assert_array_equal(inf.goal[passed], cloud[passed])
    assert (plane.signed_distance(inf.goal) > 0.02).all()
    # The failed points moved rigidly: their pairwise distances are unchanged.
    f, g = cloud[~passed], inf.goal[~passed]
    idx = np.random.default_rng(1).choice(len(f), size=(200, 2))
    np.testing.assert_allclose(
        np.linalg.norm(f[idx[:, 0]] - f[idx[:, 1]], axis=1),
        np.linalg.norm(g[idx[:, 0]] - g[idx[:, 1]], axis=1),
        atol=1e-12,
    )


def test_flat_sheet_folds_up_onto_the_target_plane():
    cloud = sheet()
    plane = Plane.from_coefficients([0.0, 2.0, 0.0, -0.04])  # normalised: y > 0.02
    assert plane.normal == (0.0, 1.0, 0.0) and plane.d == pytest.approx(-0.02)
    inf = infer_goal(cloud, plane, offset=0.03, seed=0)
    assert inf.method == "rotation" and inf.corrected == 0
    np.testing.assert_allclose(inf.fitted_normal, [0, 0, 1], atol=0.02)  # oriented up
    check_goal(cloud, plane, inf)
    check_rotation_is_minimal(inf)
    # The flap stands up on the target plane y = 0.05: (x, y, z) -> (x, 0.05, z + 0.05 - y).
    f = ~inf.passed
    expected = np.stack([cloud[f, 0], np.full(f.sum(), 0.05), cloud[f, 2] + 0.05 - cloud[f, 1]], 1)
    np.testing.assert_allclose(inf.goal[f], expected, atol=2e-3)
    assert inf.goal[f, 2].max() > 0.14  # the free edge (y = -0.08) ends 13 cm up


@pytest.mark.parametrize(
    "coefficients, tilt",
    [([1.0, 1.0, 0.0, 0.0], 0.0), ([-1.0, 1.0, 0.0, -0.01], 12.0), ([0.2, 1.0, 0.4, -0.03], 20.0)],
)
def test_tilted_planes_and_sheets(coefficients, tilt):
    cloud = sheet(tilt_deg=tilt, seed=3)
    plane = Plane.from_coefficients(coefficients)
    inf = infer_goal(cloud, plane, seed=5)
    assert inf.method == "rotation"
    assert inf.fitted_normal[2] > 0  # oriented away from the support
    check_goal(cloud, plane, inf)
    check_rotation_is_minimal(inf)
    # Rotated points lie on the target plane (the sheet is planar to 0.2 mm noise).
    assert np.abs(inf.target_plane.signed_distance(inf.goal[~inf.passed])).max() < 2e-3
    # Deterministic for a seed.
    np.testing.assert_array_equal(infer_goal(cloud, plane, seed=5).goal, inf.goal)


def test_points_far_below_the_fitted_plane_are_corrected_onto_the_target_plane():
    # A sheet draped over a support: flat on top (the RANSAC plane) for y >= -0.02, then hanging
    # down to the table. Rotated rigidly, the hanging part would end 2 cm short of the plane.
    x, y = np.meshgrid(np.linspace(-0.07, 0.07, 25), np.linspace(-0.08, 0.12, 41))
    z = np.clip(0.05 - 1.5 * np.clip(-0.02 - y, 0, None), 0.0, None)
    cloud = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    plane = Plane.from_coefficients([0, 1, 0, -0.02])
    inf = infer_goal(cloud, plane)
    np.testing.assert_allclose(inf.fitted_normal, [0, 0, 1], atol=1e-6)
    rigid = inf.transform(cloud[inf.failed])
    short = plane.signed_distance(rigid) < 0.015
    assert short.sum() == inf.corrected > 50
    assert (plane.signed_distance(inf.goal) > 0.0149).all()
    np.testing.assert_allclose(
        inf.target_plane.signed_distance(inf.goal[inf.failed][short]), 0, atol=1e-12
    )
    np.testing.assert_array_equal(inf.goal[inf.passed], cloud[inf.passed])


def test_too_few_failed_points_are_translated():
    cloud = sheet()
    cloud = cloud[cloud[:, 1] > 0.051]
    cloud = np.concatenate([cloud, [[0.0, 0.03, 0.015], [0.01, 0.04, 0.015]]])
    plane = Plane.from_coefficients([0, 1, 0, -0.02])
    inf = infer_goal(cloud, plane)
    assert inf.method == "translation" and inf.failed.sum() == 2
    assert (plane.signed_distance(inf.goal) >= 0.03 - 1e-12).all()


def test_nothing_to_do_when_all_points_pass():
    cloud = sheet()
    inf = infer_goal(cloud, [0, 1, 0, 1.0])
    assert inf.method == "none" and inf.passed.all()
    np.testing.assert_array_equal(inf.goal, cloud)


@pytest.mark.parametrize(
    "plane, message",
    [
        ([0, 0, 0, 0.1], "normal .* is zero"),
        ([0, np.nan, 0, 0.1], "NaN"),
        ([0, 1, 0], "expected 4 numbers"),
        ("0 1 zero 0", "cannot read"),
        ([0, 1, 0, -1.0], "does not intersect the workspace"),  # goal side y > 1 m
        ([0, 0, 1, -0.26], "does not intersect the workspace"),  # above the 25 cm workspace
    ],
)
def test_degenerate_planes_fail_clearly(plane, message):
    with pytest.raises(ValueError, match=message):
        check_plane(plane)


def test_pinned_points_on_the_wrong_side_fail_clearly():
    hinge = np.array([[x, 0.12, 0.0] for x in np.linspace(-0.075, 0.075, 5)])
    check_plane([0, 1, 0, -0.02], fixed_points=hinge)  # hinge beyond y = 0.02: fine
    with pytest.raises(ValueError, match="5 of 5 pinned"):
        check_plane([0, 1, 0, -0.15], fixed_points=hinge)


class FakeRobot:
    def __init__(self) -> None:
        self.p = np.array([0.0, -0.08, 0.015])
        self.moves: list[np.ndarray] = []

    def tool_position(self) -> np.ndarray:
        return self.p.copy()

    def joint_positions(self) -> np.ndarray:
        return np.zeros(6)

    def move_tool(self, delta: np.ndarray, time_limit: float) -> bool:
        self.moves.append(np.asarray(delta))
        self.p = self.p + delta
        return True


class FixedCamera:
    """A tissue that never moves: the loop must run out of rounds."""

    def __init__(self, cloud: np.ndarray) -> None:
        self.cloud = cloud

    def object_cloud(self) -> np.ndarray:
        return self.cloud


def test_loop_shifts_the_goal_each_round_and_stops_after_max_rounds():
    robot = FakeRobot()
    cfg = RetractionConfig(max_rounds=3, servo=ServoConfig(max_steps=1))
    res = Retraction(
        lambda c, g: np.array([0.0, 0.02, 0.02]), robot, FixedCamera(sheet()), cfg
    ).run([0, 1, 0, -0.02])
    assert not res.success and res.stop_reason == "max_rounds" and res.rounds == 3
    assert [r.offset for r in res.round_records] == pytest.approx([0.03, 0.05, 0.07])
    assert len(robot.moves) == 3
    assert 0.3 < res.fraction_beyond < 0.6  # the points with y > 0.02 of the still sheet


def test_loop_reports_success_with_zero_rounds_when_already_past():
    robot = FakeRobot()
    res = Retraction(lambda c, g: np.ones(3), robot, FixedCamera(sheet())).run([0, 1, 0, 0.5])
    assert res.success and res.rounds == 0 and res.stop_reason == "already_passed"
    assert robot.moves == []


def test_loop_refuses_an_unreachable_plane_before_moving():
    robot = FakeRobot()
    with pytest.raises(ValueError, match="no point could ever reach it"):
        Retraction(lambda c, g: np.ones(3), robot, FixedCamera(sheet())).run([0, 1, 0, -2.0])
    assert robot.moves == []


@pytest.mark.parametrize("family", list(PLANE_FAMILIES))
def test_plane_families_cut_the_tissue_and_spare_the_hinge(family):
    cloud = sheet(noise=0.0)
    centre = np.array([0.0, 0.02, 0.015])
    hinge_corners = np.array([[-0.075, 0.12, 0.0], [0.075, 0.12, 0.0]])
    rng = np.random.default_rng(0)
    for _ in range(50):
        p = sample_plane(family, rng, centre)
        assert np.linalg.norm(p.n) == pytest.approx(1.0)
        sd = p.signed_distance(cloud)
        assert (sd > 0).any() and (sd <= 0).any()
        assert p.signed_distance(hinge_corners).min() > 0.017
        check_plane(p, fixed_points=hinge_corners)
    with pytest.raises(ValueError, match="unknown plane family"):
        sample_plane("z", rng, centre)
