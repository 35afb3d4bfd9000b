"""PPO + hindsight relabelling: GAE and relabelling maths, learning on a toy goal task (beats
random actions), a smoke run on ShapeServo-v0 through the command, and the fixed-task env."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from deformernet.baselines.config import ActorCriticConfig, PPOConfig
from deformernet.baselines.rl import (
    ActorCritic,
    Episode,
    RLPolicy,
    gae,
    load_rl_policy,
    relabel,
    rollout_returns,
    train_ppo,
)
from deformernet.commands.train_rl import main as main_train_rl
from deformernet.geometry import chamfer_paper
from deformernet.geometry.sampling import resample_order_free
from deformernet.models.config import EncoderConfig

TINY = EncoderConfig(num_points=64, npoints=(32, 8), nsamples=(8, 8), mlps=((16,), (32,), (64,)))


class ToyShiftEnv(gym.Env):
    """A rigid point set translated by the tool; goal = the set at a random offset.

    Same observation, action and reward as ShapeServo-v0, but no physics: a quick check that
    the learner learns (PPO must beat random actions on 2-step goals).
    """

    metadata = {"render_modes": []}

    def __init__(
        self, points: int = 64, max_steps: int = 2, max_action: float = 0.02, goal_range=0.03
    ) -> None:
        rng = np.random.default_rng(12345)
        self.template = rng.uniform([-0.03, -0.04, 0.0], [0.03, 0.04, 0.01], size=(points, 3))
        self.max_steps, self.goal_range = max_steps, goal_range
        self.threshold = 0.2 * np.sqrt(points / 1024)  # same RMS distance as 0.2 on 1024 points
        box = spaces.Box(-2.0, 2.0, shape=(points, 3), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {"cloud": box, "goal": box, "tool_position": spaces.Box(-2, 2, (3,), np.float32)}
        )
        self.action_space = spaces.Box(-max_action, max_action, (3,), np.float32)
        self.max_action = max_action

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "cloud": (self.template + self.pos).astype(np.float32),
            "goal": (self.template + self.goal).astype(np.float32),
            "tool_position": self.pos.astype(np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos = np.zeros(3)
        self.goal = self.np_random.uniform(-self.goal_range, self.goal_range, 3)
        self.steps = 0
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64), -self.max_action, self.max_action)
        self.pos = self.pos + a
        self.steps += 1
        o = self._obs()
        cp = chamfer_paper(o["goal"], o["cloud"])
        terminated = cp < self.threshold
        return o, -cp, bool(terminated), bool(self.steps >= self.max_steps), {"chamfer_paper": cp}


@pytest.fixture(autouse=True)
def _one_thread(tmp_path, monkeypatch):
    torch.set_num_threads(1)
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT in the cwd


def test_order_free_resample_ignores_the_point_order_and_keeps_exact_sizes():
    pts = np.random.default_rng(3).uniform(-0.05, 0.05, (300, 3))
    shuffled = pts[np.random.default_rng(4).permutation(len(pts))]
    a, b = resample_order_free(pts, 64), resample_order_free(shuffled, 64)
    assert a.dtype == np.float32 and a.shape == (64, 3)
    np.testing.assert_array_equal(np.sort(a, axis=0), np.sort(b, axis=0))
    np.testing.assert_array_equal(resample_order_free(pts[:64], 64), pts[:64].astype(np.float32))
    assert resample_order_free(pts[:20], 64).shape == (64, 3)  # padded by repeats
    with pytest.raises(ValueError, match="at least 16"):
        resample_order_free(pts[:10], 64, name="cloud")


def test_gae_reduces_to_returns_and_td_errors():
    r = np.array([-1.0, -0.5, -0.25])
    v = np.array([0.3, -0.2, 0.1])
    g = 0.9
    adv, ret = gae(r, v, last_value=2.0, gamma=g, lam=1.0)  # lambda 1: Monte Carlo returns
    mc = [r[0] + g * r[1] + g**2 * r[2] + g**3 * 2.0, r[1] + g * r[2] + g**2 * 2.0, r[2] + g * 2.0]
    np.testing.assert_allclose(ret, mc)
    np.testing.assert_allclose(adv, np.array(mc) - v)
    adv0, _ = gae(r, v, last_value=2.0, gamma=g, lam=0.0)  # lambda 0: one-step TD errors
    np.testing.assert_allclose(adv0, r + g * np.array([v[1], v[2], 2.0]) - v)


def test_relabelling_uses_a_reached_cloud_and_recomputes_rewards():
    base = np.random.default_rng(0).uniform(0, 0.05, (64, 3))
    clouds = [base + [0.01 * t, 0.0, 0.0] for t in range(5)]  # the tool moves 1 cm per step
    ep = Episode(goal_row=99, goal_raw=base + [1.0, 0, 0])
    ep.obs_rows, ep.obs_raw = list(range(5)), clouds
    ep.actions = [np.ones(3)] * 4
    row, goal, rewards, length, terminated = relabel(ep, 3, threshold=1e-9)
    assert row == 3 and goal is clouds[3] and length == 3 and terminated
    np.testing.assert_allclose(
        rewards, [-chamfer_paper(clouds[3], clouds[t + 1]) for t in range(3)]
    )
    assert rewards[-1] == 0.0 and rewards[0] < rewards[1] < 0  # closer to the new goal each step
    # A threshold the first step already meets ends the copy there.
    big = chamfer_paper(clouds[3], clouds[1]) + 1e-6
    _, _, rewards, length, terminated = relabel(ep, 3, threshold=big)
    assert length == 1 and terminated and len(rewards) == 1
    with pytest.raises(ValueError, match="outside"):
        relabel(ep, 0, 0.1)


def test_ppo_with_relabelling_beats_random_actions_on_a_two_step_toy_goal():
    env = ToyShiftEnv()
    torch.manual_seed(0)  # the initial weights, independent of the tests run before
    model = ActorCritic(ActorCriticConfig(encoder=TINY, head=(32,), shared_encoder=True))
    cfg = PPOConfig(
        total_steps=640,
        steps_per_update=128,
        lr=2e-3,
        her_copies=1,
        success_chamfer_paper=env.threshold,
        seed=0,
    )
    model, log = train_ppo(env, cfg, model)
    assert 640 <= log.env_steps <= 641 and len(log.updates) == 5  # whole 2-step episodes
    for row in log.updates:
        for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "mean_return"):
            assert np.isfinite(row[k]), (k, row)
        assert row["transitions"] > 128  # relabelled copies were added
    assert np.isfinite(log.episode_returns).all()
    policy = RLPolicy(model, env.max_action)

    def trained(obs):
        policy.set_goal(obs["goal"])
        return policy.predict(obs["cloud"])

    rng = np.random.default_rng(0)
    seeds = list(range(1000, 1040))  # held-out goals, the same for both
    r_trained = rollout_returns(env, trained, seeds).mean()
    r_random = rollout_returns(env, lambda o: rng.uniform(-0.02, 0.02, 3), seeds).mean()
    print(f"toy returns: trained {r_trained:.3f}, random {r_random:.3f}")
    assert r_trained > r_random + 0.05, (r_trained, r_random)


def test_train_rl_command_smoke_on_shapeservo_v0(tmp_path):
    out = tmp_path / "rl"
    main_train_rl(
        [
            "--out", str(out),
            "--env", "shape-servo",
            "--task.target-vertices", "150",
            "--episode-steps", "3",
            "--ppo.total-steps", "3",
            "--ppo.steps-per-update", "3",
            "--ppo.minibatch", "4",
            "--ppo.epochs", "1",
            "--model.encoder.num-points", "64",
            "--model.encoder.npoints", "32", "8",
            "--model.encoder.nsamples", "8", "8",
            "--model.encoder.mlps.0", "16",
            "--model.encoder.mlps.1", "32",
            "--model.encoder.mlps.2", "64",
            "--no-progress",
        ]
    )  # fmt: skip
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["env_steps"] == 3 and metrics["episodes"] == 1
    row = metrics["updates"][0]
    assert all(np.isfinite(row[k]) for k in ("policy_loss", "value_loss", "mean_return"))
    assert row["mean_return"] < 0  # rewards are -chamfer_paper
    model = ActorCritic.from_pretrained(out / "last")
    assert model.info["max_action"] == pytest.approx(0.02)
    assert model.cfg.encoder.num_points == 64
    policy = load_rl_policy(out)  # the run folder (its last/ is found)
    cloud = np.random.default_rng(1).uniform(0, 0.05, (1024, 3))
    policy.set_goal(cloud + 0.01)
    dx = policy.predict(cloud)
    assert dx.shape == (3,) and np.all(np.abs(dx) <= 0.02) and np.isfinite(dx).all()


def test_fixed_task_env_keeps_object_and_grasp_and_draws_new_goals():
    from deformernet.baselines.config import BaselineTask
    from deformernet.baselines.task import TaskServoEnv
    from deformernet.envs.shape_servo import ShapeServoConfig

    env = TaskServoEnv(BaselineTask(target_vertices=150), ShapeServoConfig(max_steps=2))
    o1, i1 = env.reset(seed=0)
    o2, i2 = env.reset(seed=1)
    np.testing.assert_array_equal(i1["manipulation_point"], i2["manipulation_point"])
    np.testing.assert_allclose(o1["cloud"], o2["cloud"], atol=1e-6)  # the same start shape
    assert np.abs(i1["goal_tool_position"] - i2["goal_tool_position"]).max() > 1e-3
    obs, reward, term, trunc, info = env.step(i2["goal_tool_position"] - o2["tool_position"])
    assert reward == pytest.approx(-info["chamfer_paper"])
    assert info["chamfer_paper"] < i2["chamfer_paper"]
    from gymnasium.utils.env_checker import check_env

    check_env(env, skip_render_check=True)
    env.close()


def test_reference_data_sets_ten_times_deformernets_pairs(tmp_path, monkeypatch):
    import deformernet.baselines.rl as rl

    monkeypatch.setattr(rl, "_reference_pairs", lambda path: 2)  # a dataset of 2 training pairs
    cfg = rl.TrainRLConfig(
        out=tmp_path / "run",
        reference_data=tmp_path,
        multiplier=3.0,
        ppo=PPOConfig(steps_per_update=4, minibatch=4, epochs=1),
        model=ActorCriticConfig(encoder=TINY, head=(16,), shared_encoder=True),
        progress=False,
    )
    m = rl.train_rl(cfg, env=ToyShiftEnv(max_steps=1))
    assert cfg.ppo.total_steps == 6 and m["env_steps"] == 6  # 3 x 2 pairs, 1-step episodes
