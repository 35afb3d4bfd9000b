"""The baselines' setting: one box, one manipulation point, goals drawn from a seed.

The paper compares the methods on a single object and grasp, because RRT plans from scratch for
every goal. The object and the manipulation point come from `object_seed`; goals are made as in
training (`deformernet.sim.goals.build_goal` from the grasped start), from `goal_seed`.
Evaluation (`deformernet.evaluation.baselines`) uses a held-out goal seed; PPO trains on the same
object and grasp with goals from its own seed (the env below), so its test goals are unseen too.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from deformernet.baselines.config import BaselineTask
from deformernet.envs.shape_servo import ShapeServoConfig, ShapeServoEnv
from deformernet.sim.goals import Goal, build_goal
from deformernet.sim.objects import ObjectChoice, ObjectSpec, target_offset_range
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
    task.validate()
    rng = np.random.default_rng(np.random.SeedSequence(int(task.object_seed), spawn_key=(7,)))
    params = task.sample(rng)
    world.reset(params, seed=int(rng.integers(2**31)))
    mp = world.sample_manipulation_point(rng)
    world.grasp(mp)
    return TaskState(params, mp, world.get_state(), float(target_offset_range(params)))


def make_goal(world: SimWorld, ts: TaskState, rng: np.random.Generator) -> Goal:
    """A goal for a random target from the task's grasped start; the world is back at the start."""
    return build_goal(world, ts.offset_range, rng, start_state=ts.start_state)


class TaskServoEnv(ShapeServoEnv):
    """ShapeServo-v0 on the fixed task: the object is built once, every reset draws a new goal.

    Observation, action and reward are ShapeServo-v0's; resets cost one goal move instead of a
    scene build, which makes PPO's many short episodes affordable.
    """

    def __init__(self, task: BaselineTask | None = None, config: ShapeServoConfig | None = None):
        self.task = task or BaselineTask()
        cfg = config or ShapeServoConfig()
        for f in dataclasses.fields(ObjectChoice):  # the task's object, in the env's config
            setattr(cfg, f.name, getattr(self.task, f.name))
        super().__init__(cfg)
        self._task_state: TaskState | None = None

    def _start_episode(self, rng: np.random.Generator) -> dict[str, Any]:
        if self._task_state is None:
            self._task_state = setup_task(self.world, self.task)
        ts = self._task_state
        self.manipulation_point = ts.manipulation_point.copy()
        goal = make_goal(self.world, ts, rng)
        self.goal_cloud, self.goal_tool = goal.cloud, goal.tool_position
        return {}
