"""Two-arm episodes: a pair of grasp points chosen from the clouds (or the goal's own, by name),
both grasped, servoed, and a re-grasp of the next-best pair after a miss."""

from __future__ import annotations

import numpy as np
import pytest

from deformernet.control.config import Regrasp
from deformernet.control.servo import EpisodeRecord, ServoConfig, ShapeServo
from deformernet.evaluation.episodes import (
    servo_two_arm_with_regrasps,
    two_arm_episode,
    two_arm_rows,
)
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.objects import sample_object
from deformernet.sim.world import SimWorld, WorldConfig

LOOP_TOL = 0.2
OFFSETS = 0.05


@pytest.fixture(scope="module")
def world():
    w = SimWorld(WorldConfig(arms=2))
    yield w
    w.close()


@pytest.fixture(scope="module")
def box():
    return sample_object("box", 5, True, np.random.default_rng(1), target_vertices=200)


def held_points(world: SimWorld) -> np.ndarray:
    return np.stack([world.grasp_point, world.grasp_point2])


def still(current, goal):
    """A two-arm policy that proposes no move: every attempt ends where it started (a miss)."""
    return np.zeros((2, 3))


still.arms = 2


def servo_run(world: SimWorld, ep, policy, cfg: ServoConfig):
    """One servo run from the episode's current grasp (what the evaluations pass as `run`)."""

    def run():
        world.set_state(ep.start_state)
        robot = SimRobot(world)
        return ShapeServo(policy, robot, SimCamera(world), cfg).run(ep.goal_cloud)

    return run


def test_pair_coverage_grasps_two_separated_points_and_re_grasps_after_a_miss(world, box):
    ep, selector = two_arm_episode(
        world, box, np.random.default_rng(0), "pair-coverage", offset_range=OFFSETS
    )
    assert ep.pair_method == "pair-coverage" == selector.method == ep.selection.method
    sep = float(np.linalg.norm(ep.grasp_points[0] - ep.grasp_points[1]))
    assert sep >= ep.min_separation == pytest.approx(0.05), sep
    np.testing.assert_allclose(held_points(world), ep.grasp_points)
    assert world.held_vertices(0) and world.held_vertices(1)

    regrasp = Regrasp(regrasps=1, return_to_best=False)
    run = servo_run(world, ep, still, ServoConfig(max_steps=2))
    attempts = servo_two_arm_with_regrasps(world, run, ep, selector, regrasp, LOOP_TOL)
    assert len(attempts.records) == 2 and not attempts.returned_to_best
    first, second = attempts.tried
    np.testing.assert_allclose(second, ep.grasp_points)
    radius = regrasp.regrasp_radius_mm / 1e3
    gaps = np.linalg.norm(second[:, None] - first[None], axis=-1)
    assert gaps.min() >= radius, gaps  # a new pair, not the old one swapped
    assert np.linalg.norm(second[0] - second[1]) >= ep.min_separation
    rows = two_arm_rows(ep, attempts)
    assert [r["pair_method"] for r in rows] == ["pair-coverage"] * 2
    assert [r["result"] for r in rows] == [False, True]
    assert all(not r["success"] and r["stop_reason"] == "no_progress_small_action" for r in rows)


def test_the_oracle_pair_is_the_goal_s_and_asked_for_by_name(world, box):
    ep, selector = two_arm_episode(
        world, box, np.random.default_rng(0), "oracle", offset_range=OFFSETS
    )
    assert selector is None and ep.selection is None and ep.pair_method == "oracle"
    np.testing.assert_array_equal(ep.grasp_points, ep.goal.manipulation_points)
    np.testing.assert_allclose(held_points(world), ep.goal.manipulation_points)
    np.testing.assert_allclose(ep.mp_errors_mm, [0.0, 0.0])
    # the same seed gives the same goal as pair-coverage's, grasped elsewhere
    other, _ = two_arm_episode(
        world, box, np.random.default_rng(0), "pair-coverage", offset_range=OFFSETS
    )
    np.testing.assert_allclose(other.goal.cloud, ep.goal.cloud)
    assert other.mp_errors_mm.max() > 1.0
    # the oracle gives one pair: a miss is not re-grasped
    world.set_state(ep.start_state)
    attempts = servo_two_arm_with_regrasps(
        world, servo_run(world, ep, still, ServoConfig(max_steps=2)), ep, None, Regrasp(), LOOP_TOL
    )
    assert len(attempts.records) == 1
    assert two_arm_rows(ep, attempts)[0]["pair_method"] == "oracle"


def test_after_a_worse_re_grasp_the_episode_ends_at_the_best_pair(world, box):
    ep, selector = two_arm_episode(
        world, box, np.random.default_rng(0), "pair-coverage", offset_range=OFFSETS
    )
    finals = iter([0.5, 0.8, 0.5])  # the first pair ends closer than the second

    def run():
        c = next(finals)
        return EpisodeRecord(
            chamfer_paper=[0.9, c], chamfer_mm=[20.0, 50 * c], actions=[np.zeros((2, 3))]
        )

    regrasp = Regrasp(regrasps=1, return_to_best=True)
    attempts = servo_two_arm_with_regrasps(world, run, ep, selector, regrasp, LOOP_TOL)
    assert len(attempts.records) == 3 and attempts.returned_to_best
    np.testing.assert_allclose(attempts.tried[2], attempts.tried[0])
    np.testing.assert_allclose(held_points(world), attempts.tried[0])
    rows = two_arm_rows(ep, attempts)
    assert rows[-1]["return_to_best"] and rows[-1]["final_chamfer_paper"] == 0.5


def test_each_arm_takes_the_point_on_its_own_side_unless_asked_as_chosen(world, box):
    from deformernet.evaluation.episodes import arm_order
    from deformernet.sim.arms import instrument_gap

    world.reset(box, seed=0)
    (r0, _), (r1, _) = world.instrument_segments()
    assert r0[1] > r1[1]  # arm 0's remote centre is on the +y side
    near_1, near_0 = np.array([0.0, -0.04, 0.03]), np.array([0.0, 0.04, 0.03])
    crossed = np.stack([near_1, near_0])
    got = arm_order(world, crossed)
    np.testing.assert_array_equal(got, crossed[::-1])
    jaw = world.config.jaw_radius
    assert instrument_gap((r0, r1), got, jaw) > instrument_gap((r0, r1), crossed, jaw)
    np.testing.assert_array_equal(arm_order(world, got), got)  # already the wider order
    np.testing.assert_array_equal(arm_order(world, crossed, "as-chosen"), crossed)
    with pytest.raises(ValueError, match="pair order: 'sideways'"):
        arm_order(world, crossed, "sideways")


def test_the_chosen_pair_is_grasped_in_the_wider_gap_order(world, box):
    from deformernet.evaluation.episodes import arm_order
    from deformernet.sim.arms import instrument_gap

    ep, _ = two_arm_episode(
        world, box, np.random.default_rng(0), "pair-coverage", offset_range=OFFSETS
    )
    world.set_state(ep.rest_state)
    (r0, _), (r1, _) = world.instrument_segments()
    jaw = world.config.jaw_radius
    held = ep.grasp_points
    assert instrument_gap((r0, r1), held, jaw) >= instrument_gap((r0, r1), held[::-1], jaw)
    np.testing.assert_array_equal(arm_order(world, held), held)
    chosen, _ = two_arm_episode(
        world, box, np.random.default_rng(0), "pair-coverage", offset_range=OFFSETS,
        pair_order="as-chosen",
    )  # fmt: skip
    np.testing.assert_allclose(chosen.grasp_points[0], chosen.selection.points[0])
    world.set_state(ep.rest_state)
    np.testing.assert_allclose(held[0], arm_order(world, ep.selection.points)[0])
