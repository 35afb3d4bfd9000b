"""deformernet/ShapeServoTwoArmPose-v0: the two-arm env with both tools' rotations in the action."""

from __future__ import annotations

import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import deformernet.envs  # noqa: F401  (registers the envs)
from deformernet.envs import SHAPE_SERVO_TWO_ARM_POSE_ID
from deformernet.envs.shape_servo_pose import rotation_from_obs, turn_between
from deformernet.envs.shape_servo_two_arm import (
    ShapeServoTwoArmConfig,
    ShapeServoTwoArmPoseConfig,
    ShapeServoTwoArmPoseEnv,
    two_arm_pose_world_config,
    two_arm_world_config,
)
from deformernet.geometry.rotation import rotation_matrix
from tests.envs._helpers import SMALL, check_both_arms_beat_one, fast_world, reset_twice, small_env


@pytest.fixture(scope="module")
def env():
    yield from small_env(SHAPE_SERVO_TWO_ARM_POSE_ID, world=fast_world(two_arm_pose_world_config()))


def test_check_env_passes_and_spaces_are_12d(env):
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space.shape == (12,)
    np.testing.assert_allclose(env.action_space.high, [0.05] * 6 + [math.radians(30)] * 6)
    assert list(env.observation_space) == [
        "cloud",
        "goal",
        "tool_position",
        "tool_position2",
        "tool_rotation",
        "tool_rotation2",
    ]
    world = env.unwrapped.config.world
    assert world.arms == 2 and world.full_tool_pose and world.scene.sim.grasp_min_vertices == 6


def test_reset_is_reproducible_and_both_goal_turns_are_drawn(env):
    obs1, info1, info2 = reset_twice(env, seed=5)
    w = env.unwrapped.world
    for arm, key in ((0, "goal_turn"), (1, "goal_turn2")):
        np.testing.assert_array_equal(info1[key], info2[key])
        assert 10 <= math.degrees(np.linalg.norm(info1[key])) <= 30
        obs_key = "tool_rotation2" if arm else "tool_rotation"
        np.testing.assert_allclose(
            rotation_from_obs(obs1[obs_key]), w.tool_rotation(arm), atol=1e-6
        )
    assert not np.array_equal(info1["goal_turn"], info1["goal_turn2"])


def test_each_rotation_is_clipped_and_turns_its_own_tool(env):
    inner = env.unwrapped
    axis = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    a = np.concatenate([[0.2, 0, 0, 0, 0, -0.2], axis * math.radians(60), axis * 0.1])
    clipped = inner._clip_action(a)
    np.testing.assert_allclose(clipped[:6], [0.05, 0, 0, 0, 0, -0.05])
    np.testing.assert_allclose(clipped[6:9], axis * math.radians(30))
    np.testing.assert_allclose(clipped[9:], axis * 0.1)
    env.reset(seed=3)
    w = inner.world
    r0, r1 = w.tool_rotation(0), w.tool_rotation(1)
    t0, t1 = np.array([0.0, 0.0, math.radians(20)]), np.array([math.radians(15), 0.0, 0.0])
    env.step(np.concatenate([np.zeros(6), t0, t1]))
    assert w.angle_error_deg(rotation_matrix(t0) @ r0) < 1.5
    assert w.angle_error_deg(rotation_matrix(t1) @ r1, arm=1) < 1.5
    with pytest.raises(ValueError, match="expected 12 numbers"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0.0] * 11 + [np.inf]))


def test_bad_options_fail_clearly():
    with pytest.raises(ValueError, match="full_tool_pose"):
        ShapeServoTwoArmPoseEnv(world=two_arm_world_config(), **SMALL)
    with pytest.raises(ValueError, match="max_rotation"):
        ShapeServoTwoArmPoseEnv(max_rotation=0.0, **SMALL)
    with pytest.raises(ValueError, match="ShapeServoTwoArmPoseConfig"):
        ShapeServoTwoArmPoseEnv(config=ShapeServoTwoArmConfig())


def servo(env, seed: int, arms: tuple[int, ...], steps: int) -> list[float]:
    """Chamfers of a policy that knows both goal moves (a test oracle: each goal tool position
    and rotation), moving the arms in `arms` and holding the others still."""
    obs, info = env.reset(seed=seed)
    out = [info["chamfer_paper"]]
    for _ in range(steps):
        a = np.zeros(12)
        for arm in arms:
            s = "2" if arm else ""
            a[3 * arm : 3 * arm + 3] = info[f"goal_tool_position{s}"] - obs[f"tool_position{s}"]
            now = rotation_from_obs(obs[f"tool_rotation{s}"])
            a[6 + 3 * arm : 9 + 3 * arm] = turn_between(now, info[f"goal_tool_rotation{s}"])
        obs, _, _, _, info = env.step(a)
        out.append(info["chamfer_paper"])
    return out


def test_moving_and_turning_both_tools_beats_moving_and_turning_one():
    check_both_arms_beat_one(
        lambda: ShapeServoTwoArmPoseEnv(
            max_steps=3, success_chamfer_paper=0.0, target_vertices=200
        ),
        servo,
        ShapeServoTwoArmPoseConfig().success_chamfer_paper,
    )
