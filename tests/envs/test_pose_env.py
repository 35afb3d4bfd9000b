"""deformernet/ShapeServoPose-v0: ShapeServo-v0 with the tool's rotation in the action."""

from __future__ import annotations

import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import deformernet.envs  # noqa: F401  (registers the envs)
from deformernet.envs import SHAPE_SERVO_POSE_ID
from deformernet.envs.shape_servo import ShapeServoConfig, ShapeServoEnv
from deformernet.envs.shape_servo_pose import (
    ShapeServoPoseConfig,
    ShapeServoPoseEnv,
    rotation_from_obs,
    turn_between,
)
from deformernet.geometry.rotation import rotation_matrix
from deformernet.sim.world import WorldConfig
from tests.envs._helpers import SMALL, reset_twice, small_env


@pytest.fixture(scope="module")
def env():
    yield from small_env(SHAPE_SERVO_POSE_ID)


def test_check_env_passes_and_spaces_are_6d(env):
    check_env(env.unwrapped, skip_render_check=True)
    cfg = env.unwrapped.config
    assert env.action_space.shape == (6,)
    assert np.allclose(env.action_space.high, [0.05] * 3 + [math.radians(30)] * 3)
    assert env.observation_space["tool_rotation"].shape == (6,)
    assert cfg.world.full_tool_pose and cfg.world.scene.sim.grasp_min_vertices == 6
    assert env.spec.max_episode_steps == 10


def test_reset_is_reproducible_from_a_seed(env):
    obs1, info1, info2 = reset_twice(env, seed=5)
    np.testing.assert_array_equal(info1["goal_turn"], info2["goal_turn"])
    assert 10 <= math.degrees(np.linalg.norm(info1["goal_turn"])) <= 30
    np.testing.assert_allclose(
        rotation_from_obs(obs1["tool_rotation"]), env.unwrapped.world.tool_rotation(), atol=1e-6
    )


def test_goals_start_as_shape_servo_v0_s_for_the_same_seed(env):
    """Same object, manipulation point and offset draws; the turn is drawn after them."""
    _, info = env.reset(seed=8)
    plain = ShapeServoEnv(max_steps=1, **SMALL)
    try:
        _, plain_info = plain.reset(seed=8)
        assert plain.world.scene.params == env.unwrapped.world.scene.params
        np.testing.assert_array_equal(plain_info["manipulation_point"], info["manipulation_point"])
    finally:
        plain.close()


def test_a_rotation_action_turns_the_tool_by_it(env):
    obs, _ = env.reset(seed=3)
    world = env.unwrapped.world
    r0, p0 = world.tool_rotation(), world.tool_position()
    turn = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]) * math.radians(20)
    obs, *_ = env.step(np.concatenate([[0.0, 0.0, 0.01], turn]))
    err = world.angle_error_deg(rotation_matrix(turn) @ r0)
    assert err < 1.5, err
    assert np.abs(world.tool_position() - (p0 + [0, 0, 0.01])).max() <= 0.003
    np.testing.assert_allclose(
        rotation_from_obs(obs["tool_rotation"]), rotation_matrix(turn) @ r0, atol=0.03
    )


def test_the_rotation_is_clipped_to_max_rotation(env):
    inner = env.unwrapped
    clipped = inner._clip_action(np.array([0.2, -0.2, 0.0, 0.0, 0.0, math.radians(90)]))
    np.testing.assert_allclose(clipped, [0.05, -0.05, 0.0, 0.0, 0.0, math.radians(30)])
    env.reset(seed=3)
    r0 = inner.world.tool_rotation()
    axis = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    env.step(np.concatenate([np.zeros(3), axis * math.radians(60)]))
    err = inner.world.angle_error_deg(rotation_matrix(axis * math.radians(30)) @ r0)
    assert err < 1.5, err
    with pytest.raises(ValueError, match="expected 6 numbers"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0, 0, 0, np.nan, 0, 0]))


def _servo(env, seed: int, rotate: bool, steps: int) -> list[float]:
    """Chamfers of a policy that knows the goal-making move (a test oracle): the goal's tool
    position, and with `rotate` its rotation."""
    obs, info = env.reset(seed=seed)
    out = [info["chamfer_paper"]]
    for _ in range(steps):
        a = np.zeros(6)
        a[:3] = info["goal_tool_position"] - obs["tool_position"]
        if rotate:
            now = rotation_from_obs(obs["tool_rotation"])
            a[3:] = turn_between(now, info["goal_tool_rotation"])
        obs, _, terminated, _, info = env.step(a)
        out.append(info["chamfer_paper"])
        if terminated:
            break
    return out


def test_rotation_reaches_the_goal_and_translation_alone_does_worse():
    """Seed 2's goal turn is 27 degrees; success is ShapeServo-v0's threshold (0.2)."""
    made = ShapeServoPoseEnv(max_steps=3, success_chamfer_paper=0.0, **SMALL)  # never terminates
    try:
        pose = _servo(made, 2, rotate=True, steps=2)
        shift = _servo(made, 2, rotate=False, steps=2)
    finally:
        made.close()
    threshold = ShapeServoPoseConfig().success_chamfer_paper
    assert pose[0] > threshold and min(pose[1:]) < threshold / 2, pose
    assert min(shift[1:]) > 1.5 * min(pose[1:]), (pose, shift)


def test_bad_options_fail_clearly():
    with pytest.raises(ValueError, match="full_tool_pose"):
        ShapeServoPoseEnv(world=WorldConfig(), **SMALL)
    with pytest.raises(ValueError, match="max_rotation"):
        ShapeServoPoseEnv(max_rotation=0.0, **SMALL)
    with pytest.raises(ValueError, match="ShapeServoPoseConfig"):
        ShapeServoPoseEnv(config=ShapeServoConfig())
