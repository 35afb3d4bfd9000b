"""The da Vinci patient-side manipulator (PSM): DH kinematics and a resolved-rate controller.

Pure numpy, no simulator: the world places the tool tip from these kinematics, and the same
controller could drive a real arm's joint-velocity interface. The base frame is the remote centre
of motion (RCM); the published dVRK modified-DH table (Craig's convention) is used as is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# dVRK PSM modified DH parameters (large needle driver): alpha, a, theta offset, d offset, type.
# From the dVRK kinematics files (psm-large-needle-driver): l_RCC = 0.4318, l_tool = 0.4162,
# l_p2y = 0.0091 (pitch-to-yaw), l_tip = 0.0102 (yaw axis to the jaw tip).
L_RCC = 0.4318
L_TOOL = 0.4162
L_P2Y = 0.0091
L_TIP = 0.0102
DH_TABLE: tuple[tuple[float, float, float, float, str], ...] = (
    (np.pi / 2, 0.0, np.pi / 2, 0.0, "R"),  # outer yaw
    (-np.pi / 2, 0.0, -np.pi / 2, 0.0, "R"),  # outer pitch
    (np.pi / 2, 0.0, 0.0, -L_RCC, "P"),  # insertion
    (0.0, 0.0, 0.0, L_TOOL, "R"),  # outer roll
    (-np.pi / 2, 0.0, -np.pi / 2, 0.0, "R"),  # wrist pitch
    (-np.pi / 2, L_P2Y, -np.pi / 2, 0.0, "R"),  # wrist yaw
)
JOINT_NAMES = ("outer_yaw", "outer_pitch", "insertion", "outer_roll", "wrist_pitch", "wrist_yaw")
# Joint limits of the dVRK PSM (rad, rad, m, rad, rad, rad).
JOINT_LOWER = np.array([-1.5994, -0.9425, 0.0, -3.14, -1.3963, -1.3963])
JOINT_UPPER = np.array([1.5994, 0.9425, 0.24, 3.14, 1.3963, 1.3963])
# Velocity limits used by the resolved-rate controller (rad/s, m/s).
JOINT_VEL_MAX = np.array([1.0, 1.0, 0.2, 2.0, 2.0, 2.0])


def _mdh(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


@dataclass
class PSMConfig:
    """Where the arm stands and how its controller behaves."""

    rcm_position: tuple[float, float, float] = (0.0, 0.05, 0.20)
    """World position of the remote centre of motion (the PSM base frame origin)."""
    rcm_rpy: tuple[float, float, float] = (0.0, 0.0, 1.5707963267948966)
    """World orientation of the base frame as roll-pitch-yaw (rad)."""
    controlled_joints: tuple[int, ...] = (0, 1, 2)
    """Joints the position controller uses; the wrist holds its pose."""
    damping: float = 0.01
    """Damped-least-squares damping (metres): keeps steps bounded near singularities."""
    gain: float = 4.0
    """Proportional gain (1/s) from position error to commanded tool velocity."""
    max_tool_speed: float = 0.1
    """Commanded tool speed limit (m/s)."""
    home: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.12, 0.0, 0.0, 0.0)


def rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


@dataclass
class PSM:
    """Kinematics of one PSM placed in the world; joint state lives with the caller."""

    config: PSMConfig = field(default_factory=PSMConfig)

    def __post_init__(self) -> None:
        self.base = np.eye(4)
        self.base[:3, :3] = rpy_matrix(self.config.rcm_rpy)
        self.base[:3, 3] = self.config.rcm_position
        self.lower = JOINT_LOWER.copy()
        self.upper = JOINT_UPPER.copy()
        self.vel_max = JOINT_VEL_MAX.copy()

    def check_joints(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != (6,):
            raise ValueError(f"joint vector: expected 6 values, got {q.size}")
        if not np.isfinite(q).all():
            raise ValueError(f"joint vector: contains NaN or infinity: {q.tolist()}")
        return q

    def link_frames(self, q: np.ndarray) -> list[np.ndarray]:
        """World transforms of the six joint frames and, last, the tool tip."""
        q = self.check_joints(q)
        frames = []
        t = self.base.copy()
        for qi, (alpha, a, theta0, d0, kind) in zip(q, DH_TABLE, strict=True):
            if kind == "R":
                t = t @ _mdh(alpha, a, theta0 + qi, d0)
            else:
                t = t @ _mdh(alpha, a, theta0, d0 + qi)
            frames.append(t)
        tip = t.copy()
        tip[:3, 3] = t[:3, 3] + t[:3, 2] * L_TIP
        frames.append(tip)
        return frames

    def forward(self, q: np.ndarray) -> np.ndarray:
        """World 4x4 pose of the tool tip."""
        return self.link_frames(q)[-1]

    def tip_position(self, q: np.ndarray) -> np.ndarray:
        return self.forward(q)[:3, 3]

    def position_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Analytic 3x6 Jacobian of the tip position with respect to the joints."""
        frames = self.link_frames(q)
        p = frames[-1][:3, 3]
        jac = np.zeros((3, 6))
        for i, (_, _, _, _, kind) in enumerate(DH_TABLE):
            z = frames[i][:3, 2]
            o = frames[i][:3, 3]
            jac[:, i] = np.cross(z, p - o) if kind == "R" else z
        return jac

    def rcm_position(self) -> np.ndarray:
        return self.base[:3, 3].copy()


@dataclass
class ResolvedRateController:
    """Damped least squares on the position Jacobian, with velocity and joint-limit handling.

    The original always saturated its fastest joint; here the whole joint-velocity vector is
    scaled so that no joint exceeds its limit, which keeps the tool moving in a straight line.
    """

    psm: PSM

    def joint_velocity(self, q: np.ndarray, target: np.ndarray) -> np.ndarray:
        cfg = self.psm.config
        q = self.psm.check_joints(q)
        err = np.asarray(target, dtype=np.float64) - self.psm.tip_position(q)
        v = cfg.gain * err
        speed = np.linalg.norm(v)
        if speed > cfg.max_tool_speed:
            v *= cfg.max_tool_speed / speed
        active = list(cfg.controlled_joints)
        qdot = np.zeros(6)
        jac = self.psm.position_jacobian(q)
        # Joints at a limit and pushed outward are frozen and the rest re-solved (at most 6 passes).
        for _ in range(len(active) + 1):
            if not active:
                break
            j = jac[:, active]
            lam2 = cfg.damping**2
            sol = j.T @ np.linalg.solve(j @ j.T + lam2 * np.eye(3), v)
            qdot[:] = 0.0
            qdot[active] = sol
            blocked = [
                i
                for i in active
                if (q[i] <= self.psm.lower[i] + 1e-9 and qdot[i] < 0)
                or (q[i] >= self.psm.upper[i] - 1e-9 and qdot[i] > 0)
            ]
            if not blocked:
                break
            active = [i for i in active if i not in blocked]
        ratio = np.max(np.abs(qdot) / self.psm.vel_max)
        if ratio > 1.0:
            qdot /= ratio
        return qdot

    def step(self, q: np.ndarray, target: np.ndarray, dt: float) -> np.ndarray:
        """One control period: new joint positions, always inside the limits."""
        qdot = self.joint_velocity(q, target)
        return np.clip(q + qdot * dt, self.psm.lower, self.psm.upper)

    def inverse_kinematics(
        self, target: np.ndarray, q0: np.ndarray | None = None, iters: int = 300, tol: float = 1e-5
    ) -> np.ndarray:
        """Joints that put the tip at `target` (within the limits), by iterating the controller."""
        q = np.array(self.psm.config.home if q0 is None else q0, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        for _ in range(iters):
            err = target - self.psm.tip_position(q)
            if np.linalg.norm(err) < tol:
                break
            j = self.psm.position_jacobian(q)[:, list(self.psm.config.controlled_joints)]
            dq = j.T @ np.linalg.solve(j @ j.T + 1e-6 * np.eye(3), err)
            q[list(self.psm.config.controlled_joints)] += dq
            q = np.clip(q, self.psm.lower, self.psm.upper)
        return q
