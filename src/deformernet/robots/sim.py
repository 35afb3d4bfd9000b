"""The simulator behind the Robot/Camera protocols."""

from __future__ import annotations

import numpy as np

from deformernet.sim.world import SimWorld


class SimRobot:
    def __init__(self, world: SimWorld) -> None:
        self.world = world

    def tool_position(self) -> np.ndarray:
        return self.world.tool_position()

    def joint_positions(self) -> np.ndarray:
        return self.world.q.copy()

    def move_tool(self, delta: np.ndarray, time_limit: float) -> bool:
        return self.world.move_tool(delta, time_limit=time_limit).reached


class SimCamera:
    def __init__(self, world: SimWorld) -> None:
        self.world = world

    def object_cloud(self) -> np.ndarray:
        return self.world.observe().raw_cloud
