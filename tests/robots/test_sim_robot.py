"""The simulated arm behind the Robot protocol: how precisely a servo move is made."""

from __future__ import annotations

import numpy as np
import pytest

from deformernet.robots.sim import SimRobot
from deformernet.sim.objects import ObjectParams
from deformernet.sim.world import SimWorld, WorldConfig

BOX = {"width": 0.08, "length": 0.16, "thickness": 0.03}


def _grasped(cfg: WorldConfig) -> SimWorld:
    world = SimWorld(cfg)
    world.reset(ObjectParams(dims=BOX, young=5000.0, target_vertices=200))
    surf = world.surface_positions()
    target = np.array([0.0, surf[:, 1].max() - 0.01, surf[:, 2].max()])
    world.grasp(surf[np.argmin(np.linalg.norm(surf - target, axis=1))])
    return world


@pytest.mark.parametrize(
    ("delta_mm", "expected_mm"), [(2.0, 2.0 / 3), (4.5, 1.5), (20.0, 3.0), (1.2, 0.5)]
)
def test_a_servo_moves_tolerance_is_a_third_of_the_move_between_the_bounds(delta_mm, expected_mm):
    robot = SimRobot.__new__(SimRobot)
    robot.world = type("W", (), {"config": WorldConfig(fine_move_tolerance=0.0005)})()
    assert robot.tolerance(np.array([0.0, delta_mm, 0.0]) * 1e-3) * 1e3 == pytest.approx(
        expected_mm
    )
    robot.world.config = WorldConfig(fine_move_tolerance=None)
    assert robot.tolerance(np.array([0.0, delta_mm, 0.0]) * 1e-3) == 0.003


def test_a_two_millimetre_move_is_made_with_a_fine_tolerance_and_not_without():
    delta = np.array([0.0, 0.0, 0.002])
    coarse = _grasped(WorldConfig(hold_time=0.1, fine_move_tolerance=None))
    start = coarse.tool_position()
    SimRobot(coarse).move_tool(delta, 2.0)
    assert np.abs(coarse.tool_position() - start).max() < 1e-3  # under 3 mm: not made
    coarse.close()
    fine = _grasped(WorldConfig(hold_time=0.1, fine_move_tolerance=0.0005))
    start = fine.tool_position()
    assert SimRobot(fine).move_tool(delta, 2.0)
    assert np.abs(fine.tool_position() - (start + delta)).max() <= 0.7e-3
    fine.close()
