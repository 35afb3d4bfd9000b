"""What the servo loop needs from a robot and a camera, and nothing more.

A real system implements these two protocols (see `robots/sim.py` for the simulator's); the
closed loop in `control/servo.py` never sees anything else.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Robot(Protocol):
    def tool_position(self) -> np.ndarray:
        """Tool-tip position (3,) in the camera's world frame, metres."""
        ...

    def joint_positions(self) -> np.ndarray:
        """Current joint vector, for logging."""
        ...

    def move_tool(self, delta: np.ndarray, time_limit: float) -> bool:
        """Move the tool by `delta` (m) and return once within tolerance (True) or at the limit."""
        ...


@runtime_checkable
class Camera(Protocol):
    def object_cloud(self) -> np.ndarray:
        """The object's segmented partial-view cloud (N, 3) in the world frame, metres."""
        ...
