"""The baselines' setting: one box, one manipulation point, goals drawn from a seed.

The paper compares the methods on a single object and grasp, because RRT plans from scratch for
every goal. The object and the manipulation point come from `object_seed`; goals are made as in
training (the grasped point moved by `sample_target_offset`, the shape observed, the start
restored), from `goal_seed`. Evaluation uses a held-out goal seed; PPO trains on the same object
and grasp with goals from its own seed (the env below), so its test goals are unseen too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from deformernet.baselines.config import BaselineTask
from deformernet.envs.shape_servo import ShapeServoConfig, ShapeServoEnv
from deformernet.evaluation.episodes import GoalEpisode
from deformernet.sim.objects import (
    ObjectSpec,
    check_shape,
    check_stiffness_class,
    sample_target_offset,
    target_offset_range,
)
from deformernet.sim.world import SimWorld


@dataclass
class TaskState:
    """The prepared task: the world is grasped at `start_state`."""

    params: ObjectSpec
    manipulation_point: np.ndarray
    start_state: dict
    offset_range: float


def setup_task(world: SimWorld, task: BaselineTask) -> TaskState:
    """Build the task's object in `world`, grasp its manipulation point; deterministic in seed."""
    check_shape(task.shape)
    check_stiffness_class(task.stiffness_kpa)
    task.obj.validate()
    rng = np.random.default_rng(np.random.SeedSequence(int(task.object_seed), spawn_key=(7,)))
    params = task.obj.sample(
        task.shape, task.stiffness_kpa, task.inside, rng, int(task.target_vertices)
    )
    world.reset(params, seed=int(rng.integers(2**31)))
    mp = world.sample_manipulation_point(rng)
    world.grasp(mp)
    return TaskState(params, mp, world.get_state(), float(target_offset_range(params)))


def make_goal(world: SimWorld, ts: TaskState, rng: np.random.Generator) -> tuple[Any, Any]:
    """(goal cloud, goal tool position) for a random target; the world is back at the start."""
    world.set_state(ts.start_state)
    world.move_tool(sample_target_offset(ts.offset_range, rng))
    obs = world.observe()
    world.set_state(ts.start_state)
    return obs.cloud, obs.tool_position


def task_episodes(
    world: SimWorld, task: BaselineTask, n_goals: int, goal_seed: int
) -> list[GoalEpisode]:
    """The evaluation goals (same for every method); the world is left at the start state."""
    ts = setup_task(world, task)
    episodes = []
    for g in range(int(n_goals)):
        rng = np.random.default_rng(np.random.SeedSequence(int(goal_seed), spawn_key=(g,)))
        cloud, tool = make_goal(world, ts, rng)
        episodes.append(
            GoalEpisode(0, g, ts.params, ts.manipulation_point.copy(), cloud, tool, ts.start_state)
        )
    return episodes


class TaskServoEnv(ShapeServoEnv):
    """ShapeServo-v0 on the fixed task: the object is built once, every reset draws a new goal.

    Observation, action and reward are ShapeServo-v0's; resets cost one goal move instead of a
    scene build, which makes PPO's many short episodes affordable.
    """

    def __init__(self, task: BaselineTask | None = None, config: ShapeServoConfig | None = None):
        self.task = task or BaselineTask()
        cfg = config or ShapeServoConfig()
        cfg.shape, cfg.stiffness_kpa, cfg.inside = (
            self.task.shape,
            self.task.stiffness_kpa,
            self.task.inside,
        )
        cfg.target_vertices = self.task.target_vertices
        cfg.obj = self.task.obj
        super().__init__(cfg)
        self._task_state: TaskState | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        gym.Env.reset(self, seed=seed)
        if self._task_state is None:
            self._task_state = setup_task(self.world, self.task)
        ts = self._task_state
        self.manipulation_point = ts.manipulation_point.copy()
        self.goal_cloud, self.goal_tool = make_goal(self.world, ts, self.np_random)
        self._steps = 0
        cloud = self.world.observe().cloud
        self._obs = self._make_obs(cloud)
        return self._obs, self._info(cloud)
