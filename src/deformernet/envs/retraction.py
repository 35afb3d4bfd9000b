"""`deformernet/Retraction-v0`: move a grasped tissue layer past a plane, exposing the kidney.

See `RetractionEnv` for the spaces, reward, starting state and episode end.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces

from deformernet.control.retraction import (
    PLANE_FAMILIES,
    Plane,
    check_plane,
    fraction_beyond,
    sample_plane,
)
from deformernet.envs import RETRACTION_MAX_STEPS, require_reset
from deformernet.envs.base import ToolEnv, apply_overrides, check_render_mode
from deformernet.sim.retraction_scene import (
    kidney_exposure,
    pinned_positions,
    plane_overlay,
    retraction_grasp_point,
    retraction_world_config,
    tissue_center,
    tissue_params,
)
from deformernet.sim.world import WorldConfig


@dataclass
class RetractionEnvConfig:
    """Options of `RetractionEnv`; each can also be passed by name to `gym.make`."""

    young: float = 5000.0
    """Tissue Young's modulus (Pa)."""
    target_vertices: int = 500
    """Tetrahedral mesh resolution of the tissue layer."""
    max_steps: int = RETRACTION_MAX_STEPS
    """Steps before truncation; `gym.make`'s TimeLimit uses the registered 20 (pass
    `max_episode_steps` as well to lengthen episodes made with `gym.make`)."""
    max_action: float = 0.05
    """Per-axis clip of the tool displacement action (m)."""
    move_time_limit: float = 1.5
    """Sim seconds each action may take (the servo loop's value)."""
    family: str | None = None
    """Plane family for every reset (see PLANE_FAMILIES); None draws one at random."""
    world: WorldConfig = field(default_factory=retraction_world_config)


class RetractionEnv(ToolEnv):
    """Tissue retraction: lift a grasped tissue layer past a plane, exposing the kidney below.

    ## Description
    A thin tissue layer hinged along one edge covers a kidney (`sim.retraction_scene`); the PSM
    grasps its free part. Each episode asks to move the whole visible tissue to the goal side of
    a plane drawn from the evaluation families (`control.retraction.PLANE_FAMILIES`), the task of
    the paper's retraction experiment.

    ## Action Space
    `Box(-max_action, max_action, (3,), float32)`: the tool tip's displacement (m) in the world
    frame, clipped per axis to `max_action` (0.05) and executed within `move_time_limit` sim
    seconds. NaN or infinite actions raise ValueError.

    ## Observation Space
    `Dict` of float32 arrays:

    | key | shape | meaning |
    |-----|-------|---------|
    | `cloud` | (cloud_points, 3) | the tissue's partial-view cloud (m), FPS'd to 1024 |
    | `plane` | (4,) | the plane [nx, ny, nz, d]: unit normal, goal side n.x + d > 0 |
    | `tool_position` | (3,) | the tool tip (m) |

    ## Rewards
    `-(1 - fraction_beyond)`: minus the share of cloud points still on the wrong side of the
    plane (0 once retracted).

    ## Starting State
    The settled tissue (built on the first reset, restored on every later one), a plane from
    `family` (or a random family) placed relative to the tissue centre, and the tissue grasped
    where it lies farthest behind the plane (`retraction_grasp_point`). Drawn from
    `reset(seed=...)`'s generator.

    ## Episode End
    Terminated when every cloud point is beyond the plane (`info["is_success"]`). Truncated
    after `max_steps` steps (20); registered with `max_episode_steps=20`, so `gym.make`'s
    TimeLimit truncates at the same step.

    ## Arguments
    `gym.make("deformernet/Retraction-v0", config=RetractionEnvConfig(...), render_mode=None,
    **overrides)`: `overrides` set `RetractionEnvConfig` fields by name (`young`,
    `target_vertices`, `max_steps`, `max_action`, `move_time_limit`, `family`, `world`); an
    unknown name or plane family raises ValueError. `render_mode="rgb_array"` renders the camera
    image with the plane drawn in. `info` carries `fraction_beyond`, `kidney_exposure`,
    `is_success`, `manipulation_point`, and at reset the plane `family`.
    """

    env_name = "RetractionEnv"
    goal_key = "plane"

    def __init__(
        self,
        config: RetractionEnvConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        cfg = config or RetractionEnvConfig()
        apply_overrides(cfg, overrides, self.env_name)
        if cfg.family is not None and cfg.family not in PLANE_FAMILIES:
            raise ValueError(
                f"family: unknown plane family {cfg.family!r}; choose one of "
                f"{', '.join(PLANE_FAMILIES)} or None"
            )
        check_render_mode(render_mode)
        if cfg.world.scene_builder is None:
            raise ValueError("world.scene_builder: the retraction env needs the retraction scene")
        self._open(cfg, render_mode)
        self._rest: dict | None = None
        self.plane: Plane | None = None
        self.manipulation_point: np.ndarray | None = None

    def _goal_space(self, cloud: spaces.Box) -> spaces.Box:
        return spaces.Box(-2.0, 2.0, shape=(4,), dtype=np.float32)

    def _goal_obs(self) -> np.ndarray:
        return np.asarray(self.plane.coefficients(), dtype=np.float32)

    def _start_episode(self, rng: np.random.Generator) -> dict[str, Any]:
        if self._rest is None:  # the settled tissue is built once and restored on every reset
            params = tissue_params(self.config.young, self.config.target_vertices)
            self.world.reset(params, seed=0)
            self._rest = self.world.get_state()
        else:
            self.world.set_state(self._rest)
        family = self.config.family or str(rng.choice(list(PLANE_FAMILIES)))
        plane = sample_plane(family, rng, tissue_center(self.world))
        self.plane = check_plane(plane, fixed_points=pinned_positions(self.world))
        self.manipulation_point = retraction_grasp_point(self.world, self.plane.n, self.plane.d)
        self.world.grasp(self.manipulation_point)
        return {"family": family}

    def _info(self, cloud: np.ndarray, family: str | None = None) -> dict[str, Any]:
        beyond = fraction_beyond(cloud, self.plane)
        info = {
            "fraction_beyond": beyond,
            "kidney_exposure": kidney_exposure(self.world),
            "manipulation_point": self.manipulation_point.copy(),
            "is_success": bool(beyond >= 1.0),
        }
        if family is not None:
            info["family"] = family
        return info

    def _reward(self, info: dict[str, Any]) -> float:
        return -(1.0 - info["fraction_beyond"])

    def _move_tool(self, displacement: np.ndarray) -> None:
        self.world.move_tool(displacement, time_limit=self.config.move_time_limit)

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array" and self.plane is not None:
            require_reset(self.env_name, self._obs is not None, self._closed)
            return plane_overlay(self.world, self.plane.n, self.plane.d)
        return None
