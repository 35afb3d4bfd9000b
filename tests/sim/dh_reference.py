"""The generic DH path the closed-form PSM kinematics replace, as a test reference.

Inside `dh_kinematics()` every PSM computes its tip and position Jacobian from the generic 4x4
DH frame products (`PSM.forward`, `PSM.position_jacobian_dh`), every controller takes its
generic damped-least-squares solve, and the world places the tool from those frames. The
closed forms must give the same values to float64 rounding (tests/sim/test_speed_*.py,
tests/data/test_speed_data.py). In-process only: spawned data workers do not see it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import mujoco
import numpy as np
import pytest

from deformernet.sim.robot import PSM, ResolvedRateController
from deformernet.sim.world import SimWorld


def _tip_position(self: PSM, q: np.ndarray) -> np.ndarray:
    return self.forward(q)[:3, 3]


def _place_tool(self: SimWorld) -> None:
    """The mocap tool at the DH tip, its z-axis from the tip back up the shaft to the RCM."""
    _, d = self._require()
    self._placed_q = self.q.copy()
    self._plan = []
    tip = self.psm.forward(self.q)
    mid = self.scene.tool_mocap
    d.mocap_pos[mid] = tip[:3, 3]
    axis = tip[:3, 3] - self.psm.rcm_position()
    axis /= np.linalg.norm(axis) + 1e-12
    z = -axis
    x = np.cross([0.0, 1.0, 0.0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.stack([x, y, z], axis=1).ravel())
    d.mocap_quat[mid] = quat


@contextlib.contextmanager
def dh_kinematics() -> Iterator[None]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(PSM, "tip_position", _tip_position)
        mp.setattr(PSM, "position_jacobian", PSM.position_jacobian_dh)
        mp.setattr(ResolvedRateController, "_fast", lambda self: False)
        mp.setattr(SimWorld, "_place_tool", _place_tool)
        yield
