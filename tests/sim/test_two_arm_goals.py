"""Goals made by moving two grasped points together (`sim.goals.build_two_arm_goal`), and the
one-arm goal builder's draws and outputs, which the two-arm builder shares and leaves as they
were."""

import copy
import math

import numpy as np
import pytest

from deformernet.geometry.rotation import rotation_matrix, rotation_vector
from deformernet.sim.arms import GRASP_SEPARATION
from deformernet.sim.goals import (
    TwoArmGoal,
    build_goal,
    build_two_arm_goal,
    grasp_two_points,
)
from deformernet.sim.objects import ObjectParams, sample_target_offset
from deformernet.sim.scene import SceneConfig, SimConfig
from deformernet.sim.world import SimWorld, WorldConfig

BOX = ObjectParams(
    dims={"width": 0.08, "length": 0.18, "thickness": 0.03}, young=5000.0, target_vertices=200
)
FAST = dict(hold_time=0.2, settle_time=0.3)
RANGE = 0.04


@pytest.fixture(scope="module")
def world():
    w = SimWorld(WorldConfig(arms=2, **FAST))
    w.reset(BOX, seed=1)
    rest = w.get_state()
    yield w, rest
    w.close()


def angle_deg(r: np.ndarray) -> float:
    return math.degrees(float(np.linalg.norm(rotation_vector(r))))


def test_both_points_are_apart_grasped_and_moved_by_their_own_offsets(world):
    w, rest = world
    graspable = w.vertex_positions()[w.graspable_vertices()]
    for seed in (0, 1, 2):
        w.set_state(rest)
        goal = build_two_arm_goal(w, RANGE, np.random.default_rng(seed))
        assert isinstance(goal, TwoArmGoal)
        assert goal.separation >= GRASP_SEPARATION
        for p in goal.manipulation_points:  # both drawn from the graspable free surface
            assert np.linalg.norm(graspable - p, axis=1).min() < 1e-9
        for off in goal.offsets:  # one arm's distribution: sideways, away from the fixed side, up
            assert abs(off[0]) <= RANGE and 0 <= off[1] <= RANGE and 0 <= off[2] <= RANGE
        starts = np.stack([w.tool_position(0), w.tool_position(1)])  # back at the grasped start
        np.testing.assert_allclose(starts, goal.manipulation_points, atol=1e-3)  # grasp's IK
        assert np.abs(goal.tool_positions - (starts + goal.offsets)).max() <= 0.0035
        assert goal.min_gap >= w.config.arm_clearance
        assert set(w.held_vertices(0)).isdisjoint(w.held_vertices(1))
        np.testing.assert_array_equal(w.get_state()["physics"], goal.start_state["physics"])
        assert goal.turn is None and goal.turn2 is None and goal.tool_rotation2 is None


def test_two_arm_goals_are_reproducible_and_honour_the_separation(world):
    w, rest = world
    goals = []
    for sep in (GRASP_SEPARATION, GRASP_SEPARATION, 0.08):
        w.set_state(rest)
        goals.append(build_two_arm_goal(w, RANGE, np.random.default_rng(7), min_separation=sep))
    a, b, far = goals
    np.testing.assert_array_equal(a.manipulation_points, b.manipulation_points)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.cloud, b.cloud)
    assert far.separation >= 0.08
    np.testing.assert_array_equal(far.manipulation_point, a.manipulation_point)  # arm 0's first
    w.set_state(rest)
    with pytest.raises(RuntimeError, match="graspable point 1000 mm from it"):
        build_two_arm_goal(w, RANGE, np.random.default_rng(7), min_separation=1.0)


def test_the_arms_swap_points_when_arm_1_cannot_take_the_second():
    """On a thin cylinder with the first point near the fixed side (seed 14), every point 4 cm
    from it would cross the instruments with arm 0 there: arm 1 takes the first point."""
    cylinder = ObjectParams(
        shape="cylinder", dims={"radius": 0.02, "length": 0.15}, young=5000.0, target_vertices=200
    )
    w = SimWorld(WorldConfig(arms=2, **FAST))
    try:
        w.reset(cylinder, seed=1)
        rest = w.get_state()
        rng = np.random.default_rng(14)
        first = w.sample_manipulation_point(copy.deepcopy(rng))
        w.set_state(rest)
        p0, p1 = grasp_two_points(w, rng)
        np.testing.assert_array_equal(p1, first)
        assert np.linalg.norm(p0 - p1) >= GRASP_SEPARATION
        assert w.instrument_gap() >= w.config.arm_clearance
        np.testing.assert_array_equal(w.grasp_point, p0)
        np.testing.assert_array_equal(w.grasp_point2, p1)
    finally:
        w.close()


class _LineWorld:
    """A stand-in two-arm world: four graspable vertices on a line 5 cm apart. Vertex 0 pairs
    with nobody (every grasp beside it is refused, as the clearance refuses the real world's),
    so a first point drawn there must be drawn again. Only what `grasp_two_points` calls."""

    class config:  # noqa: N801 - the attribute the real world's config is read by
        arms = 2
        arm_clearance = 0.01

    def __init__(self, first_draws: list[int]) -> None:
        self.verts = np.array([[0.05 * i, 0.0, 0.0] for i in range(4)])
        self.first_draws = list(first_draws)
        self.held: dict[int, int] = {}
        self.restores = 0

    def vertex_positions(self) -> np.ndarray:
        return self.verts.copy()

    def graspable_vertices(self) -> np.ndarray:
        return np.arange(4)

    def get_state(self) -> dict:
        return {"held": dict(self.held)}

    def set_state(self, state: dict) -> None:
        self.held = dict(state["held"])
        self.restores += 1

    def sample_manipulation_point(self, rng: np.random.Generator) -> np.ndarray:
        rng.random()
        return self.verts[self.first_draws.pop(0)].copy()

    def grasp(self, point: np.ndarray, arm: int = 0) -> None:
        i = int(np.argmin(np.linalg.norm(self.verts - point, axis=1)))
        others = {v for a, v in self.held.items() if a != arm}
        if others and (i == 0 or 0 in others):
            self.held.pop(arm, None)
            raise ValueError("the instruments would come closer than arm_clearance")
        self.held[arm] = i


def test_a_first_point_no_second_pairs_with_is_drawn_again():
    w = _LineWorld(first_draws=[0, 2])
    p0, p1 = grasp_two_points(w, np.random.default_rng(0), min_separation=0.04)
    assert w.restores == 1  # the world went back once, for the second draw
    assert set(w.held.values()) == {int(round(p0[0] / 0.05)), int(round(p1[0] / 0.05))}
    np.testing.assert_array_equal(p0, w.verts[2])
    assert 0 not in w.held.values() and np.linalg.norm(p0 - p1) >= 0.04


def test_a_first_point_that_pairs_is_kept_without_going_back():
    w = _LineWorld(first_draws=[1])
    p0, _ = grasp_two_points(w, np.random.default_rng(0), min_separation=0.04)
    np.testing.assert_array_equal(p0, w.verts[1])
    assert w.restores == 0


def test_no_pair_in_every_draw_says_so_and_leaves_the_world_as_it_was():
    w = _LineWorld(first_draws=[0, 0, 0])
    with pytest.raises(RuntimeError, match="in 3 draws of the first point"):
        grasp_two_points(w, np.random.default_rng(0), min_separation=0.04, max_first_draws=3)
    assert w.held == {}
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="max_first_draws"):
            grasp_two_points(_LineWorld([1]), np.random.default_rng(0), max_first_draws=bad)


def test_a_start_state_keeps_both_grasps_and_one_arm_worlds_are_refused(world):
    w, rest = world
    w.set_state(rest)
    first = build_two_arm_goal(w, RANGE, np.random.default_rng(3))
    again = build_two_arm_goal(w, RANGE, np.random.default_rng(4), start_state=first.start_state)
    np.testing.assert_array_equal(again.manipulation_points, first.manipulation_points)
    assert not np.array_equal(again.offsets, first.offsets)
    w.set_state(rest)
    with pytest.raises(ValueError, match="grasp both"):
        build_two_arm_goal(w, RANGE, np.random.default_rng(3), start_state=rest)
    one = SimWorld(WorldConfig(**FAST))
    with pytest.raises(ValueError, match="this world has one arm"):
        build_two_arm_goal(one, RANGE, np.random.default_rng(3))


def test_a_turn_per_arm_is_recorded_and_drawn_after_that_arms_offset():
    scene = SceneConfig(sim=SimConfig(grasp_min_vertices=6))
    w = SimWorld(WorldConfig(arms=2, full_tool_pose=True, scene=scene, **FAST))
    try:
        w.reset(BOX, seed=1)
        rest = w.get_state()
        turn = np.array([0.0, 0.0, math.radians(20.0)])
        plain = build_two_arm_goal(w, RANGE, np.random.default_rng(2))
        w.set_state(rest)
        turned = build_two_arm_goal(w, RANGE, np.random.default_rng(2), turns=(lambda: turn, None))
        start = w.tool_rotation(0)
    finally:
        w.close()
    np.testing.assert_array_equal(plain.offsets, turned.offsets)  # the turn draws nothing here
    np.testing.assert_array_equal(turned.turn, turn)
    assert turned.turn2 is None and turned.tool_rotation2 is None
    assert angle_deg(turned.tool_rotation @ (rotation_matrix(turn) @ start).T) < 1.5


def test_the_one_arm_goal_draws_the_point_then_the_offset_and_nothing_else():
    """A one-arm goal is the documented sequence, step for step: the same numbers drawn in the
    same order and the same goal cloud as grasping, moving and observing by hand."""
    rngs = [np.random.default_rng(11), np.random.default_rng(11)]
    w = SimWorld(WorldConfig(**FAST))
    try:
        w.reset(BOX, seed=1)
        rest = w.get_state()
        goal = build_goal(w, RANGE, rngs[0])
        after_goal = w.get_state()
        w.set_state(rest)
        point = w.sample_manipulation_point(rngs[1])
        w.grasp(point)
        offset = sample_target_offset(RANGE, rngs[1])
        w.move_tool(offset)
        by_hand = w.observe().cloud
    finally:
        w.close()
    np.testing.assert_array_equal(goal.manipulation_point, point)
    np.testing.assert_array_equal(goal.offset, offset)
    np.testing.assert_array_equal(goal.cloud, by_hand)
    assert rngs[0].bit_generator.state == rngs[1].bit_generator.state
    np.testing.assert_array_equal(after_goal["physics"], goal.start_state["physics"])
    assert not isinstance(goal, TwoArmGoal) and goal.turn is None
