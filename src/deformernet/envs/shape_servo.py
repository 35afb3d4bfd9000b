"""`deformernet/ShapeServo-v0`: reach a goal shape by moving the grasped point of an object."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from deformernet.geometry import chamfer_mm, chamfer_paper
from deformernet.sim.objects import (
    ObjectOptions,
    check_shape,
    check_stiffness_class,
    sample_target_offset,
    target_offset_range,
)
from deformernet.sim.world import SimWorld, WorldConfig


@dataclass
class GoalConfig:
    """How goal shapes are made: the grasped point moved to a random target, as in training."""

    scale: float | None = None
    """Half-range m of the target offsets (m); None uses the primitive's default
    (docs/design.md 6)."""


@dataclass
class ShapeServoConfig:
    shape: str = "box"
    stiffness_kpa: int = 5
    inside: bool = True
    target_vertices: int = 500
    obj: ObjectOptions = field(default_factory=ObjectOptions)
    """The simulated object when not the `shape` primitive (a family or a mesh file)."""
    max_steps: int = 10
    max_action: float = 0.05
    """Per-axis clip of the tool displacement action (m)."""
    success_chamfer_paper: float = 0.2
    goal: GoalConfig = field(default_factory=GoalConfig)
    world: WorldConfig = field(default_factory=WorldConfig)


class ShapeServoEnv(gym.Env):
    """Observation: current and goal clouds (1024 x 3) and the tool position; reward -chamfer."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        config: ShapeServoConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        cfg = config or ShapeServoConfig()
        for k, v in overrides.items():
            if not hasattr(cfg, k):
                raise ValueError(f"ShapeServoEnv: unknown option {k!r}")
            setattr(cfg, k, v)
        check_shape(cfg.shape)
        check_stiffness_class(cfg.stiffness_kpa)
        if isinstance(cfg.obj, str):  # ShapeServoEnv(obj="ellipsoid") or a mesh path
            cfg.obj = ObjectOptions(object=cfg.obj)
        cfg.obj.validate()
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: {render_mode!r} not supported; use 'rgb_array'")
        self.config = cfg
        self.render_mode = render_mode
        n = cfg.world.cloud_points
        box = spaces.Box(-2.0, 2.0, shape=(n, 3), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "cloud": box,
                "goal": box,
                "tool_position": spaces.Box(-2.0, 2.0, shape=(3,), dtype=np.float32),
            }
        )
        a = cfg.max_action
        self.action_space = spaces.Box(-a, a, shape=(3,), dtype=np.float32)
        self.world = SimWorld(cfg.world)
        self.goal_cloud: np.ndarray | None = None
        self.goal_tool: np.ndarray | None = None
        self._steps = 0
        self._obs: dict[str, np.ndarray] | None = None

    def _make_obs(self, cloud: np.ndarray) -> dict[str, np.ndarray]:
        return {
            "cloud": cloud.astype(np.float32),
            "goal": self.goal_cloud.astype(np.float32),
            "tool_position": self.world.tool_position().astype(np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        cfg = self.config
        params = cfg.obj.sample(cfg.shape, cfg.stiffness_kpa, cfg.inside, rng, cfg.target_vertices)
        self.world.reset(params, seed=int(rng.integers(2**31)))
        self.manipulation_point = self.world.sample_manipulation_point(rng)
        self.world.grasp(self.manipulation_point)
        start = self.world.get_state()
        m = cfg.goal.scale or target_offset_range(params)
        self.world.move_tool(sample_target_offset(m, rng))
        goal_obs = self.world.observe()
        self.goal_cloud = goal_obs.cloud
        self.goal_tool = goal_obs.tool_position
        self.world.set_state(start)
        self._steps = 0
        cloud = self.world.observe().cloud
        self._obs = self._make_obs(cloud)
        info = self._info(cloud)
        return self._obs, info

    def _info(self, cloud: np.ndarray) -> dict[str, Any]:
        return {
            "chamfer_paper": chamfer_paper(self.goal_cloud, cloud),
            "chamfer_mm": chamfer_mm(self.goal_cloud, cloud),
            "goal_tool_position": self.goal_tool.copy(),
            "manipulation_point": self.manipulation_point.copy(),
        }

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("ShapeServoEnv: call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (3,):
            raise ValueError(f"action: expected 3 numbers (tool displacement, m), got {a.size}")
        if not np.isfinite(a).all():
            raise ValueError(f"action: contains NaN or infinity: {a.tolist()}")
        a = np.clip(a, -self.config.max_action, self.config.max_action)
        self.world.move_tool(a)
        cloud = self.world.observe().cloud
        self._steps += 1
        info = self._info(cloud)
        reward = -info["chamfer_paper"]
        terminated = info["chamfer_paper"] < self.config.success_chamfer_paper
        truncated = (not terminated) and self._steps >= self.config.max_steps
        self._obs = self._make_obs(cloud)
        return self._obs, float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode == "rgb_array":
            return self.world.render_rgb()
        return None

    def close(self) -> None:
        self.world.close()
