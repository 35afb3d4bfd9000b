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
        return self.world.move_tool(
            delta, time_limit=time_limit, tolerance=self.tolerance(delta)
        ).reached

    def tolerance(self, delta: np.ndarray) -> float:
        """The controller's per-axis tolerance for a servo move of `delta` (m):
        `WorldConfig.fine_move_tolerance` <= a third of its largest axis <= `move_tolerance`."""
        cfg = self.world.config
        if cfg.fine_move_tolerance is None:
            return cfg.move_tolerance
        third = float(np.abs(np.asarray(delta, dtype=np.float64)).max()) / 3.0
        return min(cfg.move_tolerance, max(cfg.fine_move_tolerance, third))


class SimCamera:
    def __init__(self, world: SimWorld) -> None:
        self.world = world

    def object_cloud(self) -> np.ndarray:
        return self.world.observe().raw_cloud
