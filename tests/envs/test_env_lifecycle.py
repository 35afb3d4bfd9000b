"""step() before reset() and after close() raise Gymnasium's ResetNeeded, not AttributeError."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from deformernet.envs import ResetNeeded
from deformernet.envs.retraction import RetractionEnv
from deformernet.envs.shape_servo import ShapeServoEnv


def test_reset_needed_is_gymnasiums_error_and_a_runtime_error():
    assert issubclass(ResetNeeded, gymnasium.error.ResetNeeded)
    assert issubclass(ResetNeeded, RuntimeError)


@pytest.mark.parametrize("cls", [ShapeServoEnv, RetractionEnv])
def test_step_before_reset_raises_reset_needed(cls):
    env = cls(target_vertices=150, max_steps=1)
    with pytest.raises(gymnasium.error.ResetNeeded, match=r"call reset\(\) before step"):
        env.step(np.zeros(3))


def test_step_and_render_after_close_raise_reset_needed_and_reset_reopens():
    env = ShapeServoEnv(target_vertices=150, max_steps=2, render_mode="rgb_array")
    env.reset(seed=0)
    env.close()
    with pytest.raises(gymnasium.error.ResetNeeded, match="closed; call reset"):
        env.step(np.zeros(3))
    with pytest.raises(gymnasium.error.ResetNeeded, match="closed; call reset"):
        env.render()
    env.reset(seed=0)
    obs, *_ = env.step(np.zeros(3))
    assert np.isfinite(obs["cloud"]).all()
    env.close()
