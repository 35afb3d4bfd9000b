import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import TimeLimit

import deformernet.envs  # noqa: F401  (registers the envs)
from deformernet.envs import SHAPE_SERVO_ID
from deformernet.envs.retraction import RetractionEnv, RetractionEnvConfig
from deformernet.envs.shape_servo import ShapeServoConfig, ShapeServoEnv
from deformernet.envs.shape_servo_pose import ShapeServoPoseEnv
from deformernet.envs.shape_servo_two_arm import ShapeServoTwoArmEnv, ShapeServoTwoArmPoseEnv
from tests.envs._helpers import small_env


@pytest.fixture(scope="module")
def env():
    yield from small_env(SHAPE_SERVO_ID)


def test_check_env_passes(env):
    check_env(env.unwrapped, skip_render_check=True)


def test_moving_to_the_goal_tool_position_reaches_the_goal(env):
    obs, info = env.reset(seed=11)
    assert obs["cloud"].shape == (1024, 3) and obs["goal"].shape == (1024, 3)
    assert info["is_success"] is False
    start = info["chamfer_paper"]
    for _ in range(3):
        a = info["goal_tool_position"] - obs["tool_position"]
        obs, reward, terminated, truncated, info = env.step(a)
        assert info["is_success"] is terminated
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


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return out.stdout.strip()


@pytest.mark.parametrize(
    "imports",
    ["import deformernet.envs, gymnasium as gym", "import gymnasium as gym, deformernet.envs"],
)
def test_import_of_the_envs_registers_both_with_their_time_limit(imports):
    """`import deformernet.envs` is enough for gym.make, in either order, without mujoco."""
    out = _run(
        f"import sys; {imports}; "
        "print(gym.spec('deformernet/ShapeServo-v0').max_episode_steps, "
        "gym.spec('deformernet/Retraction-v0').max_episode_steps, "
        "sorted(set(sys.modules) & {'mujoco', 'torch', 'open3d', 'scipy'}))"
    )
    steps = f"{ShapeServoConfig().max_steps} {RetractionEnvConfig().max_steps}"
    assert out == f"{steps} []"


def test_import_deformernet_alone_loads_neither_gymnasium_nor_numpy():
    """Only `deformernet.envs` registers (the CLI's --help stays instant)."""
    assert (
        _run("import sys, deformernet; print(sorted(set(sys.modules) & {'gymnasium', 'numpy'}))")
        == "[]"
    )


def test_gym_make_truncates_where_the_env_does(env):
    """TimeLimit (from the registration) and the env's own max_steps end episodes together."""
    assert isinstance(env, TimeLimit) and env.spec.max_episode_steps == ShapeServoConfig().max_steps
    made = gym.make("deformernet/ShapeServo-v0", target_vertices=150, max_steps=2)
    try:
        obs, info = made.reset(seed=3)
        away = obs["tool_position"] - info["goal_tool_position"]  # never reaches the goal
        a = 0.01 * away / np.linalg.norm(away)
        ends = [made.step(a)[2:4] for _ in range(2)]
        assert ends == [(False, False), (False, True)]
    finally:
        made.close()


@pytest.mark.parametrize(
    "cls",
    [ShapeServoEnv, RetractionEnv, ShapeServoPoseEnv, ShapeServoTwoArmEnv, ShapeServoTwoArmPoseEnv],
)
def test_env_docstrings_have_the_gymnasium_sections(cls):
    for section in (
        "Description",
        "Action Space",
        "Observation Space",
        "Rewards",
        "Starting State",
        "Episode End",
        "Arguments",
    ):
        assert f"## {section}\n" in cls.__doc__, section


def test_retraction_env_reports_is_success_on_reset_and_every_step():
    env = gym.make("deformernet/Retraction-v0", target_vertices=200, max_steps=1)
    try:
        obs, info = env.reset(seed=4)
        assert info["is_success"] is False and info["fraction_beyond"] < 1
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, 0.02]))
        assert info["is_success"] is terminated
        assert truncated is not terminated  # max_steps 1: the first step ends the episode
    finally:
        env.close()
