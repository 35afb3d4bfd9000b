"""`deformernet/ShapeServo-v0`: reach a goal shape by moving the grasped point of an object.

See `ShapeServoEnv` for the spaces, reward, starting state and episode end.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from deformernet.envs import SHAPE_SERVO_MAX_STEPS, require_reset
from deformernet.geometry import chamfer_mm, chamfer_paper
from deformernet.sim.goals import build_goal
from deformernet.sim.objects import ObjectChoice, ObjectOptions, target_offset_range
from deformernet.sim.world import SimWorld, WorldConfig


@dataclass
class GoalConfig:
    """How goal shapes are made: the grasped point moved to a random target, as in training."""

    scale: float | None = None
    """Half-range m of the target offsets (m); None uses the primitive's default
    (docs/design.md 6)."""


@dataclass
class ShapeServoConfig(ObjectChoice):
    """Options of `ShapeServoEnv`; each can also be passed by name to `gym.make`: the object
    block's (`shape`, `stiffness`, `inside`, `target_vertices`, `obj`: the simulated object
    when not the `shape` primitive, a family or a mesh file) and the episode's below."""

    max_steps: int = SHAPE_SERVO_MAX_STEPS
    """Steps before truncation; `gym.make`'s TimeLimit uses the registered 10 (pass
    `max_episode_steps` as well to lengthen episodes made with `gym.make`)."""
    max_action: float = 0.05
    """Per-axis clip of the tool displacement action (m)."""
    success_chamfer_paper: float = 0.2
    """Success (and termination) below this chamfer_paper to the goal."""
    goal: GoalConfig = field(default_factory=GoalConfig)
    world: WorldConfig = field(default_factory=WorldConfig)


class ShapeServoEnv(gym.Env):
    """Shape servoing: deform an object into a goal shape by moving its grasped point.

    ## Description
    A deformable object (a box, cylinder or hemisphere primitive, another family or a mesh; its
    size and stiffness drawn at every reset) lies on a table with one side fixed; a dVRK PSM
    holds it at a manipulation point. The goal is the object's shape after that point was moved
    to a random target (the training data's target distribution) and the object settled
    (`deformernet.sim.goals.build_goal`, as in every evaluation). The agent sees partial-view
    point clouds from a depth camera and moves the tool until the clouds match (docs/design.md).

    ## Action Space
    `Box(-max_action, max_action, (3,), float32)`: the tool tip's displacement (m) in the world
    frame, clipped per axis to `max_action` (0.05) and executed by the PSM's controller until it
    is reached or times out. NaN or infinite actions raise ValueError.

    ## Observation Space
    `Dict` of float32 arrays:

    | key | shape | meaning |
    |-----|-------|---------|
    | `cloud` | (cloud_points, 3) | current partial-view object cloud (m), FPS'd to 1024 |
    | `goal` | (cloud_points, 3) | the goal shape's cloud, fixed for the episode |
    | `tool_position` | (3,) | the tool tip (m) |

    ## Rewards
    `-chamfer_paper(goal, cloud)` after every step (goal->current nearest-neighbour norm on the
    1024-point clouds, in metres; 0 is a perfect match).

    ## Starting State
    A new object and stiffness (from `shape`, `stiffness`, `inside` or `obj`), a random
    graspable manipulation point grasped, and a goal made from it; the object starts grasped and
    un-deformed. Everything is drawn from `reset(seed=...)`'s generator.

    ## Episode End
    Terminated when `chamfer_paper < success_chamfer_paper` (0.2; `info["is_success"]`).
    Truncated after `max_steps` steps (10); registered with `max_episode_steps=10`, so
    `gym.make`'s TimeLimit truncates at the same step.

    ## Arguments
    `gym.make("deformernet/ShapeServo-v0", config=ShapeServoConfig(...), render_mode=None,
    **overrides)`: `overrides` set `ShapeServoConfig` fields by name (`shape`, `stiffness`,
    `inside`, `target_vertices`, `obj`, `max_steps`, `max_action`, `success_chamfer_paper`,
    `goal`, `world`); an unknown name raises ValueError. `render_mode="rgb_array"` renders the
    camera image. `info` carries `chamfer_paper`, `chamfer_mm`, `is_success`,
    `goal_tool_position` and `manipulation_point` (the goal's oracle point).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        config: ShapeServoConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        cfg = config or ShapeServoConfig()
        names = {f.name for f in dataclasses.fields(cfg)}
        for k, v in overrides.items():
            if k not in names:
                raise ValueError(f"ShapeServoEnv: unknown option {k!r}")
            setattr(cfg, k, v)
        if isinstance(cfg.obj, str):  # ShapeServoEnv(obj="ellipsoid") or a mesh path
            cfg.obj = ObjectOptions(object=cfg.obj)
        cfg.validate()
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
        self._closed = False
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

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        self._closed = False
        rng = self.np_random
        cfg = self.config
        params = cfg.sample(rng)
        self.world.reset(params, seed=int(rng.integers(2**31)))
        goal = build_goal(self.world, cfg.goal.scale or target_offset_range(params), rng)
        self.manipulation_point = goal.manipulation_point
        self.goal_cloud, self.goal_tool = goal.cloud, goal.tool_position
        self._steps = 0
        cloud = self.world.observe().cloud
        self._obs = self._make_obs(cloud)
        info = self._info(cloud)
        return self._obs, info

    def _info(self, cloud: np.ndarray) -> dict[str, Any]:
        chamfer = chamfer_paper(self.goal_cloud, cloud)
        return {
            "chamfer_paper": chamfer,
            "chamfer_mm": chamfer_mm(self.goal_cloud, cloud),
            "goal_tool_position": self.goal_tool.copy(),
            "manipulation_point": self.manipulation_point.copy(),
            "is_success": bool(chamfer < self.config.success_chamfer_paper),
        }

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        require_reset("ShapeServoEnv", self._obs is not None, self._closed)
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
        terminated = info["is_success"]
        truncated = (not terminated) and self._steps >= self.config.max_steps
        self._obs = self._make_obs(cloud)
        return self._obs, float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            require_reset("ShapeServoEnv", self._obs is not None, self._closed)
            return self.world.render_rgb()
        return None

    def close(self) -> None:
        self.world.close()
        self._closed = True
