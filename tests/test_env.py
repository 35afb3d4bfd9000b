import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import deformernet.envs  # noqa: F401  (registers the envs)
from deformernet.envs.shape_servo import ShapeServoEnv


@pytest.fixture(scope="module")
def env():
    e = gym.make("deformernet/ShapeServo-v0", target_vertices=150, max_steps=3)
    yield e
    e.close()


def test_check_env_passes(env):
    check_env(env.unwrapped, skip_render_check=True)


def test_moving_to_the_goal_tool_position_reaches_the_goal(env):
    obs, info = env.reset(seed=11)
    assert obs["cloud"].shape == (1024, 3) and obs["goal"].shape == (1024, 3)
    start = info["chamfer_paper"]
    for _ in range(3):
        a = info["goal_tool_position"] - obs["tool_position"]
        obs, reward, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            break
    assert info["chamfer_paper"] < start
    assert reward == pytest.approx(-info["chamfer_paper"])
    assert terminated


def test_nan_action_and_unknown_options_fail_clearly(env):
    env.reset(seed=1)
    with pytest.raises(ValueError, match="action: contains NaN"):
        env.step(np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match="unknown object type"):
        ShapeServoEnv(shape="torus")
    with pytest.raises(ValueError, match="unknown option"):
        ShapeServoEnv(colour="red")


def test_env_servoes_another_family_with_object_options():
    env = ShapeServoEnv(obj="capsule", target_vertices=300, max_steps=1)
    try:
        obs, info = env.reset(seed=2)
        assert env.world.scene.params.family == "capsule"
        obs, reward, terminated, truncated, info = env.step(np.zeros(3))
        assert np.isfinite(reward) and (terminated or truncated)
    finally:
        env.close()
    with pytest.raises(ValueError, match="neither a family"):
        ShapeServoEnv(obj="banana")
