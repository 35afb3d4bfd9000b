"""Tissue wrapping with two arms: grasp the sheet's free edge and carry it round the vessel.

The user gives the vessel (its axis, centre and radius, as retraction takes a plane); the goal
is inferred from it (`sim.wrapping_scene.wrap_goal`: the sheet rolled onto the vessel, keeping
arclength). From the camera cloud alone the controller

1. finds the free edge: the sheet's points reaching farthest from the vessel along the wrap
   direction (the side of the vessel the free part lies on), and picks two points on it,
   `inset` inside its ends along the vessel's axis (`free_edge_grasps`);
2. reads each point's place in the goal, i.e. how far round the vessel it goes (`goal_angles`);
3. moves both tools together through waypoints on circles about the vessel's axis
   (`wrap_waypoints`): at fractions of each point's goal angle, a stand-off from the surface
   that tightens as the sheet closes, ending past the goal angle so that the sheet is drawn
   taut over the vessel's far side.

Success is the vessel's covered fraction (`sim.wrapping_scene.wrap_coverage` >= 95 %), measured
on the simulator's tissue mesh in evaluations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import numpy as np

from deformernet.config import Range
from deformernet.robots.interface import TwoArmRobot
from deformernet.sim.wrapping_scene import WRAP_DIRECTION, Vessel, cross_section, wrap_goal


@dataclass
class WrapConfig:
    """The wrap controller's waypoints and grasp choice (docs/retraction.md, "Tissue wrapping")."""

    fractions: Annotated[tuple[float, ...], Range(gt=0, le=2)] = (
        0.2,
        0.4,
        0.6,
        0.8,
        0.9,
        1.0,
        1.1,
        1.2,
    )
    """Each waypoint's angle round the vessel, as a fraction of the grasped point's goal angle;
    past 1 the sheet is pulled on beyond the goal, over the far side."""
    standoff_mm: Annotated[tuple[float, ...], Range(ge=0, le=100)] = (
        15.0, 15.0, 15.0, 12.0, 10.0, 9.0, 8.0, 7.0,
    )  # fmt: skip
    """Each waypoint's distance (mm) from the vessel's surface to the tool, one per fraction."""
    inset_mm: Annotated[float, Range(ge=0, le=100)] = 10.0
    """The two grasp points lie this far inside the free edge's ends."""
    edge_band_mm: Annotated[float, Range(gt=0, le=100)] = 10.0
    """Cloud points within this of the farthest along the wrap direction count as the free
    edge."""
    min_height_mm: Annotated[float, Range(ge=0, le=100)] = 5.0
    """No waypoint goes lower than this above the table."""
    move_time_limit_s: Annotated[float, Range(gt=0, le=1000)] = 3.0
    """Each waypoint move's time limit (simulated seconds)."""

    def validate(self) -> None:
        if not self.fractions or len(self.fractions) != len(self.standoff_mm):
            raise ValueError(
                f"--wrap.standoff-mm: one per --wrap.fractions ({len(self.fractions)}), "
                f"got {len(self.standoff_mm)}"
            )
        if any(b <= a for a, b in zip(self.fractions, self.fractions[1:], strict=False)):
            raise ValueError(f"--wrap.fractions: must increase, got {list(self.fractions)}")


def _frame(vessel: Vessel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Centre c, axis a, and the cross-section's u (towards the free part) and w (up)."""
    c, a = vessel.frame()
    u, w = cross_section(a, np.asarray(WRAP_DIRECTION, dtype=np.float64))
    return c, a, u, w


def free_edge_grasps(
    cloud: np.ndarray, vessel: Vessel, cfg: WrapConfig | None = None
) -> np.ndarray:
    """Two grasp points (2 x 3) on the sheet's free edge, from its cloud: the points reaching
    farthest from the vessel along the wrap direction (within `edge_band_mm` of the farthest),
    the two nearest `inset_mm` inside the cloud's ends along the vessel's axis, the outermost
    there; the first point is the one lower along the axis."""
    cfg = cfg or WrapConfig()
    pts = np.asarray(cloud, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 8:
        raise ValueError(f"cloud: expected at least 8 points (N, 3), got shape {pts.shape}")
    c, a, u, _ = _frame(vessel)
    out = (pts - c) @ u
    edge_mask = out > out.max() - cfg.edge_band_mm / 1e3
    edge, reach = pts[edge_mask], out[edge_mask]
    along = (edge - c) @ a
    span = (pts - c) @ a
    inset = cfg.inset_mm / 1e3
    chosen = []
    for target in (span.min() + inset, span.max() - inset):
        gap = np.abs(along - target)
        near = np.flatnonzero(gap < 0.004)
        if len(near) == 0:
            near = np.flatnonzero(gap <= gap.min() + 1e-9)
        chosen.append(edge[near[np.argmax(reach[near])]])  # the outermost point there
    return np.array(chosen)


def goal_angles(vessel: Vessel, cloud: np.ndarray, grasps: np.ndarray) -> np.ndarray:
    """How far round the vessel (radians, from straight below its axis towards the free side,
    in [90, 450) degrees) each grasped point goes in the goal inferred from the vessel
    (`wrap_goal` of the cloud)."""
    return _goal_and_angles(vessel, np.asarray(cloud, dtype=np.float64), grasps)[1]


def _goal_and_angles(
    vessel: Vessel, cloud: np.ndarray, grasps: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(the goal of the cloud's points, the grasps' `goal_angles`), from one `wrap_goal` of the
    cloud and the grasps together."""
    goal = wrap_goal(vessel, np.concatenate([cloud, grasps]))
    c, a, u, w = _frame(vessel)
    rel = goal[len(cloud) :] - c
    rel = rel - np.outer(rel @ a, a)
    angle = np.arctan2(rel @ u, -(rel @ w)) % (2 * math.pi)
    # The free edge goes over the top (past 90 degrees): a goal beyond a full turn (the sheet
    # run on along the tangent) reads as a small angle; count it past 360 instead.
    return goal[: len(cloud)], np.where(angle < math.pi / 2, angle + 2 * math.pi, angle)


def wrap_waypoints(
    vessel: Vessel, grasps: np.ndarray, angles: np.ndarray, cfg: WrapConfig | None = None
) -> np.ndarray:
    """The tools' waypoints (K x 2 x 3): for each fraction f, each point at angle f x its goal
    angle on the circle of radius (vessel radius + stand-off) about the axis, at its own place
    along the axis, never below `min_height_mm`."""
    cfg = cfg or WrapConfig()
    cfg.validate()
    c, a, u, w = _frame(vessel)
    along = (np.asarray(grasps) - c) @ a
    out = np.empty((len(cfg.fractions), len(grasps), 3))
    for k, (f, stand) in enumerate(zip(cfg.fractions, cfg.standoff_mm, strict=True)):
        rho = vessel.radius + stand / 1e3
        t = f * np.asarray(angles)
        out[k] = c + along[:, None] * a + rho * (np.sin(t)[:, None] * u - np.cos(t)[:, None] * w)
        out[k, :, 2] = np.maximum(out[k, :, 2], cfg.min_height_mm / 1e3)
    return out


@dataclass
class WrapPlan:
    """What `plan_wrap` reads from the flat sheet's cloud."""

    grasps: np.ndarray
    """The two grasp points chosen from the cloud (2 x 3)."""
    goal: np.ndarray
    """The goal inferred from the vessel for the cloud's points (`wrap_goal`, N x 3)."""
    goal_angles_deg: np.ndarray
    waypoints: np.ndarray
    """The tool targets (K x 2 x 3)."""


def carry_round(
    robot: TwoArmRobot, waypoints: np.ndarray, cfg: WrapConfig | None = None
) -> tuple[list[list[bool]], list[bool]]:
    """Move both grasped tools through `waypoints` (K x 2 x 3), each move relative to where
    the tools are (`robot.move_tools`); returns per waypoint each tool's reached flag and
    whether the move was blocked."""
    cfg = cfg or WrapConfig()
    reached, blocked = [], []
    for target in waypoints:
        move = robot.move_tools(target - robot.tool_positions(), cfg.move_time_limit_s)
        reached.append([bool(r) for r in move.reached])
        blocked.append(bool(move.blocked))
    return reached, blocked


def plan_wrap(cloud: np.ndarray, vessel: Vessel, cfg: WrapConfig | None = None) -> WrapPlan:
    """From one camera cloud of the flat sheet (`Camera.object_cloud()`): the grasps, the goal,
    the grasps' goal angles and the waypoints (the moves are `carry_round`'s, once both tools
    hold their points). The goal is inferred once, for the cloud and the grasps together."""
    cfg = cfg or WrapConfig()
    cloud = np.asarray(cloud, dtype=np.float64)
    grasps = free_edge_grasps(cloud, vessel, cfg)
    goal, angles = _goal_and_angles(vessel, cloud, grasps)
    waypoints = wrap_waypoints(vessel, grasps, angles, cfg)
    return WrapPlan(grasps, goal, np.degrees(angles), waypoints)


__all__ = [
    "WrapConfig",
    "WrapPlan",
    "carry_round",
    "free_edge_grasps",
    "goal_angles",
    "plan_wrap",
    "wrap_waypoints",
]
