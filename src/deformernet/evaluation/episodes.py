"""Test episodes as the paper builds them: an object, a manipulation point and a goal shape made
by moving the grasped point to a random target (exactly as in training), then the start restored.

Shared by every evaluation command so that methods compare on identical goals.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from deformernet.sim.objects import (
    ObjectParams,
    sample_object,
    sample_target_offset,
    target_offset_range,
)
from deformernet.sim.world import SimWorld


@dataclass
class GoalEpisode:
    """One prepared episode; the world is left grasped at the start state when yielded."""

    object_index: int
    goal_index: int
    params: ObjectParams
    manipulation_point: np.ndarray
    goal_cloud: np.ndarray
    goal_tool_position: np.ndarray
    start_state: dict


def goal_episodes(
    world: SimWorld,
    shape: str,
    stiffness_kpa: int,
    inside: bool,
    n_objects: int,
    goals_per_object: int,
    seed: int,
    target_vertices: int = 500,
) -> Iterator[GoalEpisode]:
    """Yield episodes object by object; each goal has its own manipulation point and target.

    Seeds come from (seed, inside, object, goal) so every method sees the same goals.
    """
    for i in range(n_objects):
        ss = np.random.SeedSequence(seed, spawn_key=(int(inside), i))
        rng = np.random.default_rng(ss)
        params = sample_object(shape, stiffness_kpa, inside, rng, target_vertices)
        world.reset(params, seed=int(rng.integers(2**31)))
        rest = world.get_state()
        m = target_offset_range(params)
        for g in range(goals_per_object):
            grng = np.random.default_rng(
                np.random.SeedSequence(seed, spawn_key=(int(inside), i, g))
            )
            world.set_state(rest)
            mp = world.sample_manipulation_point(grng)
            world.grasp(mp)
            start = world.get_state()
            world.move_tool(sample_target_offset(m, grng))
            goal = world.observe()
            world.set_state(start)
            yield GoalEpisode(i, g, params, mp, goal.cloud, goal.tool_position, start)
