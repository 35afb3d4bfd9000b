"""Shared pieces of the environment tests: small objects, a quick two-arm world, the module-wide
env fixture's body, the reset-reproducibility check and the both-arms-beat-one check."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import gymnasium as gym
import numpy as np

from deformernet.envs.shape_servo_two_arm import two_arm_world_config
from deformernet.sim.world import WorldConfig

SMALL = {"target_vertices": 150}
"""150-vertex objects: quick to simulate, enough for every check here."""


def fast_world(cfg: WorldConfig | None = None) -> WorldConfig:
    """`cfg` (default: the two-arm env's world) with shorter holds and settling (the checks need
    no settled object)."""
    cfg = two_arm_world_config() if cfg is None else cfg
    cfg.hold_time, cfg.settle_time = 0.2, 0.3
    return cfg


def small_env(env_id: str, **options: Any) -> Iterator[gym.Env]:
    """For a module's `env` fixture (`yield from small_env(...)`): the registered `env_id` with
    SMALL objects and 3-step episodes (`options` set more), closed after the module's tests."""
    env = gym.make(env_id, max_steps=3, **SMALL, **options)
    yield env
    env.close()


def reset_twice(env: gym.Env, seed: int) -> tuple[dict, dict, dict]:
    """Reset `env` twice with `seed` and check both observations are identical; returns (the
    observation, the first reset's info, the second's) for the caller's own checks."""
    obs1, info1 = env.reset(seed=seed)
    obs2, info2 = env.reset(seed=seed)
    for k in obs1:
        np.testing.assert_array_equal(obs1[k], obs2[k], err_msg=k)
    return obs1, info1, info2


def check_both_arms_beat_one(
    make: Callable[[], gym.Env],
    servo: Callable[..., list[float]],
    threshold: float,
) -> None:
    """Seed 3 (box, points 79 mm apart): `servo` with both arms against each arm alone, on the
    env `make` builds: both must get below half the threshold, each arm alone stay 1.5x off."""
    env = make()
    try:
        both = servo(env, 3, (0, 1), steps=2)
        only0 = servo(env, 3, (0,), steps=2)
        only1 = servo(env, 3, (1,), steps=2)
    finally:
        env.close()
    assert both[0] > threshold and min(both[1:]) < threshold / 2, both
    assert min(only0[1:]) > 1.5 * min(both[1:]), (both, only0)
    assert min(only1[1:]) > 1.5 * min(both[1:]), (both, only1)
