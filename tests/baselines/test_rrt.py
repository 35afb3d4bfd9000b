"""RRT in joint space: steering respects the limits, a path is found to an easy goal and
replaying it reproduces the planned shape, tight limits are never left."""

from __future__ import annotations

import numpy as np
import pytest

from deformernet.baselines.config import BaselineTask
from deformernet.baselines.rrt import JointSpaceRRT, RRTConfig, steer
from deformernet.baselines.task import make_goal, setup_task
from deformernet.geometry import chamfer_paper
from deformernet.sim.goals import build_goal
from deformernet.sim.robot import JOINT_UPPER
from deformernet.sim.world import SimWorld


@pytest.fixture(scope="module")
def task(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:  # MuJoCo writes MUJOCO_LOG.TXT in the cwd
        mp.chdir(tmp_path_factory.mktemp("rrt"))
        world = SimWorld()
        ts = setup_task(world, BaselineTask(target_vertices=150))
        yield world, ts
        world.close()


def test_goals_from_the_task_start_are_seeded_and_leave_the_start_restored(task):
    world, ts = task
    rng = np.random.default_rng(5)
    goal = make_goal(world, ts, rng)
    np.testing.assert_array_equal(goal.manipulation_point, ts.manipulation_point)
    assert np.all(np.abs(goal.offset) <= ts.offset_range) and goal.offset[1:].min() >= 0
    np.testing.assert_array_equal(world.get_state()["physics"], ts.start_state["physics"])
    again = build_goal(world, ts.offset_range, np.random.default_rng(5), start_state=ts.start_state)
    np.testing.assert_array_equal(again.cloud, goal.cloud)
    np.testing.assert_array_equal(again.tool_position, goal.tool_position)
    assert chamfer_paper(goal.cloud, world.observe().cloud) > 0  # the goal is deformed
    world.set_state(goal.state)  # the goal configuration can be looked at again
    np.testing.assert_array_equal(world.tool_position(), goal.tool_position)
    world.set_state(ts.start_state)


def test_steer_clips_to_the_limits_and_rejects_blocked_steps():
    lo, hi = np.zeros(3), np.ones(3)
    u = steer(np.full(3, 0.5), np.array([0.5, 0.5, 5.0]), 0.1, lo, hi, 0.25)
    np.testing.assert_allclose(u, [0.5, 0.5, 0.6])  # a full step towards the sample
    u = steer(np.array([0.5, 0.5, 0.97]), np.array([0.5, 0.9, 5.0]), 0.1, lo, hi, 0.25)
    assert u is not None and np.all(u <= hi) and u[2] == 1.0  # clipped onto the limit
    # At the limit and pushed outward: clipping leaves no progress, the extension is rejected.
    assert steer(np.array([0.5, 0.5, 1.0]), np.array([0.5, 0.5, 3.0]), 0.1, lo, hi, 0.25) is None
    u = steer(np.full(3, 0.5), np.array([0.52, 0.5, 0.5]), 0.1, lo, hi, 0.25)
    np.testing.assert_allclose(u, [0.52, 0.5, 0.5])  # a near sample is reached exactly


def test_rrt_finds_a_path_to_an_easy_goal_and_the_path_replays(task):
    world, ts = task
    world.set_state(ts.start_state)
    world.move_tool(np.array([0.02, 0.01, 0.015]))  # the goal: one small move away
    goal = world.observe().cloud
    world.set_state(ts.start_state)
    start_cp = chamfer_paper(goal, world.observe().cloud)
    tol = 0.15
    assert start_cp > tol  # the start is not already in the goal region
    rrt = JointSpaceRRT(world, RRTConfig(max_samples=40, tolerance=tol, seed=0))
    res = rrt.plan(goal, ts.start_state)
    assert res.success and res.stop_reason == "success"
    assert res.final_chamfer_paper < tol < res.initial_chamfer_paper
    assert len(res.path_q) >= 2 and res.samples <= 40
    assert res.propagations >= len(res.path_q) - 1 and res.physics_steps > 0
    assert res.observations == res.nodes and res.planning_s > 0
    assert res.best_chamfer_history == sorted(res.best_chamfer_history, reverse=True)
    lo, hi = world.psm.lower, world.psm.upper
    for q in res.tree_q:
        assert np.all(q >= lo) and np.all(q <= hi)
        np.testing.assert_array_equal(q[3:], ts.start_state["q"][3:])  # the wrist stays fixed
    replay = rrt.execute(res.path_targets, ts.start_state)
    assert chamfer_paper(goal, replay) == pytest.approx(res.final_chamfer_paper, abs=1e-9)


def test_rrt_never_leaves_tight_joint_limits(task):
    world, ts = task
    q0 = ts.start_state["q"][:3].copy()
    half = np.array([0.03, 0.03, 0.03 * 0.15])  # 0.03 scaled units on every joint
    cfg = RRTConfig(
        max_samples=12,
        tolerance=1e-6,  # unreachable: the planner uses its whole budget
        joint_lower=tuple(q0 - half),
        joint_upper=tuple(q0 + half),
        seed=1,
    )
    far_goal = np.ones((64, 3))
    res = JointSpaceRRT(world, cfg).plan(far_goal, ts.start_state)
    assert not res.success and res.stop_reason == "sample_budget" and res.samples == 12
    assert res.rejected_limits > 0  # extensions pushing out of the box were rejected
    assert res.nodes > 1  # ... while steps inside it were taken
    for q in res.tree_q:
        assert np.all(q[:3] >= q0 - half - 1e-12) and np.all(q[:3] <= q0 + half + 1e-12)
    np.testing.assert_array_equal(world.psm.upper, JOINT_UPPER)  # the PSM's limits are restored
    # A box of zero width: every extension is rejected before any simulation.
    cfg.joint_lower = cfg.joint_upper = tuple(q0)
    res = JointSpaceRRT(world, cfg).plan(far_goal, ts.start_state)
    assert res.rejected_limits == res.samples == 12 and res.propagations == 0 and res.nodes == 1
