"""deformernet/ShapeServoTwoArm-v0: ShapeServo-v0 with two arms, each holding its own point."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import deformernet.envs  # noqa: F401  (registers the envs)
from deformernet.envs import SHAPE_SERVO_MAX_STEPS, SHAPE_SERVO_TWO_ARM_ID
from deformernet.envs.shape_servo import GoalConfig, ShapeServoConfig
from deformernet.envs.shape_servo_two_arm import ShapeServoTwoArmEnv, TwoArmGoalConfig
from deformernet.sim.arms import GRASP_SEPARATION
from deformernet.sim.world import WorldConfig
from tests.envs._helpers import SMALL, check_both_arms_beat_one, fast_world, reset_twice, small_env


@pytest.fixture(scope="module")
def env():
    yield from small_env(SHAPE_SERVO_TWO_ARM_ID, world=fast_world())


def test_check_env_passes_and_spaces_hold_both_arms(env):
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space.shape == (6,)
    np.testing.assert_allclose(env.action_space.high, [0.05] * 6)
    assert list(env.observation_space) == ["cloud", "goal", "tool_position", "tool_position2"]
    assert env.spec.max_episode_steps == SHAPE_SERVO_MAX_STEPS
    assert env.unwrapped.config.world.arms == 2


def test_reset_is_reproducible_from_a_seed_and_the_points_are_apart(env):
    obs1, info1, info2 = reset_twice(env, seed=5)
    for k in ("manipulation_point", "manipulation_point2", "goal_tool_position2"):
        np.testing.assert_array_equal(info1[k], info2[k], err_msg=k)
    sep = np.linalg.norm(info1["manipulation_point"] - info1["manipulation_point2"])
    assert sep >= GRASP_SEPARATION
    world = env.unwrapped.world
    np.testing.assert_allclose(obs1["tool_position2"], world.tool_position(1), atol=1e-6)
    assert info1["blocked"] is False and info1["instrument_gap"] >= world.config.arm_clearance


def test_actions_are_clipped_per_axis_and_too_close_targets_refused(env):
    env.reset(seed=0)  # the action checks run in step()
    inner = env.unwrapped
    clipped = inner._clip_action(np.array([0.2, -0.2, 0.0, 0.01, 0.3, -0.07]))
    np.testing.assert_allclose(clipped, [0.05, -0.05, 0.0, 0.01, 0.05, -0.05])
    with pytest.raises(ValueError, match="expected 6 numbers"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0, 0, 0, np.nan, 0, 0]))
    wide = ShapeServoTwoArmEnv(max_steps=2, max_action=0.2, world=fast_world(), **SMALL)
    try:
        obs, _ = wide.reset(seed=5)
        onto = obs["tool_position2"] - obs["tool_position"]  # arm 0's tip onto arm 1's
        obs2, _, _, _, info = wide.step(np.concatenate([onto, np.zeros(3)]))
        assert info["blocked"] is True
        np.testing.assert_array_equal(obs2["tool_position"], obs["tool_position"])
    finally:
        wide.close()


def test_bad_options_fail_clearly():
    with pytest.raises(ValueError, match="world.arms: must be 2"):
        ShapeServoTwoArmEnv(world=WorldConfig(), **SMALL)
    with pytest.raises(ValueError, match="TwoArmGoalConfig"):
        ShapeServoTwoArmEnv(goal=GoalConfig(), **SMALL)
    with pytest.raises(ValueError, match="min_separation"):
        ShapeServoTwoArmEnv(goal=TwoArmGoalConfig(min_separation=-1.0))
    with pytest.raises(ValueError, match="ShapeServoTwoArmConfig"):
        ShapeServoTwoArmEnv(config=ShapeServoConfig())


def servo(env, seed: int, arms: tuple[int, ...], steps: int) -> list[float]:
    """Chamfers of a policy that knows the goal's tool targets (a test oracle), moving the arms
    in `arms` towards theirs and holding the others still."""
    obs, info = env.reset(seed=seed)
    out = [info["chamfer_paper"]]
    for _ in range(steps):
        a = np.zeros(6)
        if 0 in arms:
            a[:3] = info["goal_tool_position"] - obs["tool_position"]
        if 1 in arms:
            a[3:] = info["goal_tool_position2"] - obs["tool_position2"]
        obs, _, _, _, info = env.step(a)
        out.append(info["chamfer_paper"])
    return out


def test_moving_both_points_reaches_the_goal_closer_than_moving_one():
    check_both_arms_beat_one(
        lambda: ShapeServoTwoArmEnv(max_steps=3, success_chamfer_paper=0.0, target_vertices=200),
        servo,
        ShapeServoConfig().success_chamfer_paper,
    )
