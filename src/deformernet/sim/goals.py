"""Goal shapes as the paper makes them, in one place for every consumer.

A goal is the object deformed by moving the grasped (manipulation) point by a random offset
(`sample_target_offset`: sideways, away from the fixed side, upwards) and letting it settle; its
camera view is the goal cloud, and the grasped, un-deformed start is restored afterwards. The
environments, every evaluation and the baselines build their goals with `build_goal`, so that
goals made from the same seed are the same everywhere (random numbers are drawn in one order:
the manipulation point, then the offset).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from deformernet.sim.objects import sample_target_offset
from deformernet.sim.world import Observation, SimWorld


@dataclass
class Goal:
    """One goal; the world it was made in is back at `start_state`."""

    manipulation_point: np.ndarray
    """The grasped point whose move made the goal (the oracle manipulation point)."""
    offset: np.ndarray
    """The tool displacement that made the goal (m)."""
    start_state: dict
    """Grasped at `manipulation_point`, un-deformed: where servoing starts."""
    state: dict
    """The settled goal configuration (to observe it again, e.g. through a noisy camera)."""
    observation: Observation
    """The camera's view of the goal."""
    view: Any = None
    """What the caller's `view` returned at the goal (None without one)."""

    @property
    def cloud(self) -> np.ndarray:
        """The goal cloud (FPS'd to the world's `cloud_points`)."""
        return self.observation.cloud

    @property
    def tool_position(self) -> np.ndarray:
        """Where the tool tip ended at the goal (m)."""
        return self.observation.tool_position

    @property
    def organized(self) -> np.ndarray:
        """H x W x 3 organized cloud of the goal view."""
        return self.observation.organized


def build_goal(
    world: SimWorld,
    offset_range: np.ndarray | float,
    rng: np.random.Generator,
    *,
    start_state: dict | None = None,
    view: Callable[[], Any] | None = None,
) -> Goal:
    """Make a goal in `world`: grasp, move the tool by a sampled offset, observe, restore.

    Without `start_state` the manipulation point is drawn from `rng`
    (`SimWorld.sample_manipulation_point`) and grasped from the world's current state; with it,
    that grasped state is restored and its grasp point kept. The offset is then drawn from `rng`
    (`sample_target_offset(offset_range, rng)`). `view`, if given, is called at the goal before
    the world's own observation (a segmenting camera, say) and its result kept in `Goal.view`.
    """
    if start_state is None:
        point = world.sample_manipulation_point(rng)
        world.grasp(point)
        start_state = world.get_state()
    else:
        world.set_state(start_state)
        if world.grasp_point is None:
            raise ValueError("start_state: nothing is grasped in it; a goal moves a grasped point")
        point = world.grasp_point.copy()
    offset = sample_target_offset(offset_range, rng)
    world.move_tool(offset)
    state = world.get_state()
    seen = None if view is None else view()
    observation = world.observe()
    world.set_state(start_state)
    return Goal(point, offset, start_state, state, observation, seen)
