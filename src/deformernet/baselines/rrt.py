"""RRT in the PSM's joint space with the simulator as its forward model (the paper's baseline).

The planner grows a tree over the three positioning joints (outer yaw, outer pitch, insertion;
the wrist keeps its start pose). Each node holds the full simulator state it was reached in,
because a deformable object's shape depends on how it got there (contact, friction), not only
on the joints. One extension:

1. sample a configuration: uniform in a box of +-`sample_range` around the start or, with
   probability `goal_bias`, a Gaussian perturbation of the best node so far
   (the goal is a region of *shape* space, chamfer_paper < tolerance, with no configuration to
   sample, so "goal bias" here means growing greedily from the node closest in shape);
2. steer: from the nearest node (scaled joint metric), at most `step_size` towards the sample,
   clipped to the joint limits; rejected if clipping leaves less than `min_progress` of the
   step (samples may lie beyond the limits: this clip-and-reject is what keeps nodes inside);
3. propagate: restore the parent's simulator state, drive the tool with the resolved-rate
   controller to the forward kinematics of the new joints (`move_tool_to`), hold for
   `settle_s`; rejected if the tip would go below `min_tip_z` (the table) or the reached joints
   leave the limits, or the simulation diverges;
4. observe the cloud; the node is in the goal region when chamfer_paper(goal, cloud) < tolerance.

Distances and steps are in radians for the two revolute joints and in metres / `insertion_scale`
for the prismatic insertion (0.15 m per rad: about the RCM-to-tip distance, so one step moves the
tip by roughly the same amount along every axis).

Why not OMPL: its control planners propagate an OMPL state (here the joints) with a callback, but
our forward model's real state is the whole FEM simulation, which OMPL does not carry; a
propagator would have to look the parent's simulator state up in a side table keyed by OMPL
state pointers, which is fragile and hides the simulator calls we want to count. This numpy RRT
is short and records planning time, simulator propagations, physics steps and observations.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np

from deformernet.config import (
    COORDINATE,
    COUNT,
    FRACTION,
    POSITIVE,
    SEED,
    TIME_S,
    Range,
)
from deformernet.geometry import chamfer_paper
from deformernet.sim.world import SimulationDiverged, SimWorld


@dataclass
class RRTConfig:
    """Planner settings; the original: step 0.05 rad, up to 10,000 samples, tolerance 0.1."""

    step_size: Annotated[float, POSITIVE] = 0.05
    """extension length in the scaled joint space (rad)"""
    insertion_scale: Annotated[float, POSITIVE] = 0.15
    """metres of insertion per scaled unit (rad) in distances and steps"""
    max_samples: Annotated[int, COUNT] = 10000
    time_budget_s: Annotated[float | None, TIME_S] = None
    """wall-clock limit per plan; None = samples only"""
    tolerance: Annotated[float, Range(gt=0, le=10)] = 0.1
    """goal region: chamfer_paper(goal, cloud) below this"""
    goal_bias: Annotated[float, FRACTION] = 0.3
    """probability of sampling around the best node instead of uniformly"""
    goal_bias_sigma: Annotated[float, Range(ge=0, le=1e6)] = 1.0
    """std of that perturbation, in steps"""
    sample_range: Annotated[float, POSITIVE] = 0.6
    """uniform samples lie within this (scaled) distance of the start per joint"""
    min_progress: Annotated[float, FRACTION] = 0.25
    """reject an extension that clipping to the limits shortens below this fraction of a step"""
    min_tip_z: Annotated[float, COORDINATE] = 0.0
    """reject tool targets below this height (m; the table top is z = 0)"""
    move_time_limit_s: Annotated[float, TIME_S] = 1.0
    """simulated time allowed for one extension's motion"""
    reach_tolerance: Annotated[float, Range(gt=0, le=1)] = 0.001
    """per-axis tool error that ends the motion (m); the servo loop's 3 mm is as large as a
    whole step here"""
    settle_s: Annotated[float, Range(ge=0, le=1e6)] = 0.2
    """simulated time the target is held after each motion, so the shape is (nearly) at rest"""
    joint_lower: Annotated[tuple[float, float, float] | None, Range(ge=-3.15, le=3.15)] = None
    """override the PSM's limits of the three joints (tests, restricted workspaces)"""
    joint_upper: Annotated[tuple[float, float, float] | None, Range(ge=-3.15, le=3.15)] = None
    seed: Annotated[int, SEED] = 0


@dataclass
class Node:
    u: np.ndarray
    """scaled joint coordinates of the three planning joints"""
    q: np.ndarray
    """all six joints as reached"""
    state: dict
    parent: int
    chamfer: float
    tip: np.ndarray
    target: np.ndarray
    """the joint target the controller was driven to (the reached q differs by its tolerance)"""


@dataclass
class RRTResult:
    success: bool
    stop_reason: str
    path_q: list[np.ndarray]
    """joint vectors from the start to the returned node (the best one when not successful)"""
    path_tips: list[np.ndarray]
    path_targets: list[np.ndarray]
    """the joint targets of each extension along the path (what `execute` replays)"""
    initial_chamfer_paper: float
    final_chamfer_paper: float
    final_cloud: np.ndarray
    final_state: dict
    planning_s: float
    samples: int
    nodes: int
    propagations: int
    """simulator forward-model calls (one per attempted extension that reached the simulator)"""
    physics_steps: int
    observations: int
    rejected_limits: int
    rejected_workspace: int
    rejected_diverged: int
    best_chamfer_history: list[float] = field(default_factory=list)
    tree_q: list[np.ndarray] = field(default_factory=list)
    """reached joints of every node of the tree (root first)"""

    def summary(self) -> dict:
        return {
            "success": self.success,
            "stop_reason": self.stop_reason,
            "initial_chamfer_paper": self.initial_chamfer_paper,
            "final_chamfer_paper": self.final_chamfer_paper,
            "path_length": len(self.path_q) - 1,
            "planning_s": self.planning_s,
            "samples": self.samples,
            "nodes": self.nodes,
            "propagations": self.propagations,
            "physics_steps": self.physics_steps,
            "observations": self.observations,
            "rejected_limits": self.rejected_limits,
            "rejected_workspace": self.rejected_workspace,
            "rejected_diverged": self.rejected_diverged,
        }


def steer(
    u_near: np.ndarray,
    u_rand: np.ndarray,
    step: float,
    lower: np.ndarray,
    upper: np.ndarray,
    min_progress: float,
) -> np.ndarray | None:
    """At most `step` from u_near towards u_rand, clipped to [lower, upper]; None if clipping
    leaves less than `min_progress * step` of motion (the extension is rejected)."""
    d = u_rand - u_near
    n = float(np.linalg.norm(d))
    if n < 1e-12:
        return None
    u_new = u_near + d * min(1.0, step / n)
    clipped = np.clip(u_new, lower, upper)
    if float(np.linalg.norm(clipped - u_near)) < min_progress * min(step, n):
        return None
    return clipped


class JointSpaceRRT:
    """Plan in `world` (grasped, at the start state) towards a goal cloud."""

    def __init__(self, world: SimWorld, config: RRTConfig | None = None) -> None:
        self.world = world
        self.cfg = config or RRTConfig()
        self.joints = list(world.psm.config.controlled_joints)
        if len(self.joints) != 3:
            raise ValueError(f"RRT plans over 3 positioning joints, got {self.joints}")
        kinds = np.array([1.0, 1.0, self.cfg.insertion_scale])
        self.scale = kinds
        lo = np.asarray(world.psm.lower)[self.joints]
        hi = np.asarray(world.psm.upper)[self.joints]
        if self.cfg.joint_lower is not None:
            lo = np.maximum(lo, np.asarray(self.cfg.joint_lower, dtype=np.float64))
        if self.cfg.joint_upper is not None:
            hi = np.minimum(hi, np.asarray(self.cfg.joint_upper, dtype=np.float64))
        if np.any(lo > hi):
            raise ValueError(f"RRT joint limits: lower {lo.tolist()} above upper {hi.tolist()}")
        self.q_lower, self.q_upper = lo, hi

    def _u(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(q, dtype=np.float64)[self.joints] / self.scale

    def _q(self, u: np.ndarray, q_template: np.ndarray) -> np.ndarray:
        q = np.array(q_template, dtype=np.float64)
        q[self.joints] = u * self.scale
        return q

    def _propagate(self, parent: Node, q_target: np.ndarray) -> tuple[dict, int]:
        """Restore the parent's state and drive the tool to fk(q_target) with the resolved-rate
        controller (one physics step per control period) until within `reach_tolerance` or
        `move_time_limit_s`, then keep commanding it for `settle_s` while the object settles.
        Returns (new state, physics steps)."""
        w, cfg = self.world, self.cfg
        w.set_state(parent.state)
        target = w.psm.tip_position(q_target)
        t0 = w.time
        while w.time - t0 < cfg.move_time_limit_s - 1e-9:
            if np.all(np.abs(target - w.tool_position()) <= cfg.reach_tolerance):
                break
            w.step(target)
        t1 = w.time
        while w.time - t1 < cfg.settle_s - 1e-9:
            w.step(target)
        dt = w.scene.model.opt.timestep
        return w.get_state(), int(round((w.time - t0) / dt))

    def plan(self, goal_cloud: np.ndarray, start_state: dict | None = None) -> RRTResult:
        """Grow the tree from the start state (default: the world's current state).

        While planning, the controller clips the joints to the planner's limits (which may be
        narrower than the PSM's), so no motion leaves them; the PSM's limits are restored after.
        """
        psm = self.world.psm
        saved = psm.lower.copy(), psm.upper.copy()
        psm.lower[self.joints] = self.q_lower
        psm.upper[self.joints] = self.q_upper
        try:
            return self._plan(goal_cloud, start_state)
        finally:
            psm.lower[:], psm.upper[:] = saved

    def _plan(self, goal_cloud: np.ndarray, start_state: dict | None) -> RRTResult:
        cfg, w = self.cfg, self.world
        rng = np.random.default_rng(np.random.SeedSequence(int(cfg.seed)))
        t0 = time.perf_counter()
        if start_state is None:
            start_state = w.get_state()
        w.set_state(start_state)
        cloud0 = w.observe().cloud
        cp0 = chamfer_paper(goal_cloud, cloud0)
        root = Node(self._u(w.q), w.q.copy(), start_state, -1, cp0, w.tool_position(), w.q.copy())
        nodes = [root]
        us = [root.u]
        lo_u, hi_u = self.q_lower / self.scale, self.q_upper / self.scale
        # The sampling box is not cut to the limits: samples beyond them are clipped by `steer`.
        box_lo, box_hi = root.u - cfg.sample_range, root.u + cfg.sample_range
        best, best_cloud = 0, cloud0
        counts = dict(samples=0, propagations=0, steps=0, obs=1, limits=0, workspace=0, diverged=0)
        history = [cp0]
        reason = "sample_budget"
        if cp0 < cfg.tolerance:
            reason = "start_in_goal"
        while reason != "start_in_goal" and counts["samples"] < cfg.max_samples:
            if cfg.time_budget_s is not None and time.perf_counter() - t0 > cfg.time_budget_s:
                reason = "time_budget"
                break
            counts["samples"] += 1
            if rng.random() < cfg.goal_bias:
                u_rand = nodes[best].u + rng.normal(0.0, cfg.goal_bias_sigma * cfg.step_size, 3)
            else:
                u_rand = rng.uniform(box_lo, box_hi)
            near = int(np.argmin(((np.asarray(us) - u_rand) ** 2).sum(1)))
            u_new = steer(nodes[near].u, u_rand, cfg.step_size, lo_u, hi_u, cfg.min_progress)
            if u_new is None:
                counts["limits"] += 1
                continue
            q_new = self._q(u_new, nodes[near].q)
            if w.psm.tip_position(q_new)[2] < cfg.min_tip_z:
                counts["workspace"] += 1
                continue
            counts["propagations"] += 1
            try:
                state, steps = self._propagate(nodes[near], q_new)
            except SimulationDiverged:
                counts["diverged"] += 1
                continue
            counts["steps"] += steps
            q_reached = w.q.copy()
            u_reached = self._u(q_reached)
            if np.any(u_reached < lo_u - 1e-9) or np.any(u_reached > hi_u + 1e-9):
                counts["limits"] += 1
                continue
            cloud = w.observe().cloud
            counts["obs"] += 1
            cp = chamfer_paper(goal_cloud, cloud)
            nodes.append(Node(u_reached, q_reached, state, near, cp, w.tool_position(), q_new))
            us.append(u_reached)
            if cp < nodes[best].chamfer:
                best, best_cloud = len(nodes) - 1, cloud
            history.append(nodes[best].chamfer)
            if cp < cfg.tolerance:
                reason = "success"
                break
        path, i = [], best
        while i >= 0:
            path.append(nodes[i])
            i = nodes[i].parent
        path.reverse()
        w.set_state(nodes[best].state)
        return RRTResult(
            success=nodes[best].chamfer < cfg.tolerance,
            stop_reason=reason,
            path_q=[n.q.copy() for n in path],
            path_tips=[n.tip.copy() for n in path],
            path_targets=[n.target.copy() for n in path],
            initial_chamfer_paper=cp0,
            final_chamfer_paper=nodes[best].chamfer,
            final_cloud=best_cloud,
            final_state=nodes[best].state,
            planning_s=time.perf_counter() - t0,
            samples=counts["samples"],
            nodes=len(nodes),
            propagations=counts["propagations"],
            physics_steps=counts["steps"],
            observations=counts["obs"],
            rejected_limits=counts["limits"],
            rejected_workspace=counts["workspace"],
            rejected_diverged=counts["diverged"],
            best_chamfer_history=history,
            tree_q=[n.q.copy() for n in nodes],
        )

    def execute(self, path_targets: list[np.ndarray], start_state: dict) -> np.ndarray:
        """Replay a plan's `path_targets` from the start state; the final cloud.

        The simulator is deterministic, so this reproduces the planned shape (tests check it);
        on a real robot the same joint waypoints would be sent open loop.
        """
        w = self.world
        w.set_state(start_state)
        state = start_state
        for q in path_targets[1:]:
            node = Node(self._u(w.q), w.q.copy(), state, -1, 0.0, w.tool_position(), q)
            state, _ = self._propagate(node, q)
        return w.observe().cloud
