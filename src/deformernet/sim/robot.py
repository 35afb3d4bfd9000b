"""The da Vinci patient-side manipulator (PSM): DH kinematics and a resolved-rate controller.

Pure numpy, no simulator: the world places the tool tip from these kinematics, and the same
controller could drive a real arm's joint-velocity interface. The base frame is the remote centre
of motion (RCM); the published dVRK modified-DH table (Craig's convention) is used as is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np

from deformernet.config import COORDINATE, Range, option_errors
from deformernet.geometry.rotation import rotation_vector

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

    rcm_position: Annotated[tuple[float, float, float], COORDINATE] = (0.0, 0.05, 0.20)
    """World position of the remote centre of motion (the PSM base frame origin)."""
    rcm_rpy: Annotated[tuple[float, float, float], Range(ge=-10, le=10)] = (
        0.0,
        0.0,
        1.5707963267948966,
    )
    """World orientation of the base frame as roll-pitch-yaw (rad)."""
    controlled_joints: Annotated[tuple[int, ...], Range(ge=0, le=5)] = (0, 1, 2)
    """Joints the position controller uses; the wrist holds its pose."""
    damping: Annotated[float, Range(gt=0, le=1)] = 0.01
    """Damped-least-squares damping (metres): keeps steps bounded near singularities."""
    gain: Annotated[float, Range(gt=0, le=1000)] = 4.0
    """Proportional gain (1/s) from position error to commanded tool velocity."""
    max_tool_speed: Annotated[float, Range(gt=0, le=10)] = 0.1
    """Commanded tool speed limit (m/s)."""
    home: Annotated[tuple[float, float, float, float, float, float], Range(ge=-3.15, le=3.15)] = (
        0.0,
        0.0,
        0.12,
        0.0,
        0.0,
        0.0,
    )
    rotation_gain: Annotated[float | None, Range(gt=0, le=1000)] = None
    """Pose control: gain (1/s) from the rotation error (axis-angle, rad) to the commanded
    angular velocity; None: `gain`."""
    max_tool_angular_speed: Annotated[float | None, Range(gt=0, le=100)] = None
    """Pose control: commanded tool angular speed limit (rad/s); None: 1 rad/s."""

    def pose_gains(self) -> tuple[float, float]:
        """(rotation gain, angular speed limit) of pose control, the defaults filled in."""
        rg = self.gain if self.rotation_gain is None else self.rotation_gain
        wmax = 1.0 if self.max_tool_angular_speed is None else self.max_tool_angular_speed
        return float(rg), float(wmax)


@dataclass
class SecondPSMConfig(PSMConfig):
    """The second arm (`WorldConfig.arms` 2): the same options as the first; by default its
    remote centre of motion is the first's default mirrored through the object's middle along
    the long axis, (0, -0.05, 0.20), its base turned half a turn about the vertical, so the two
    instruments reach in from opposite ends of the workspace."""

    rcm_position: tuple[float, float, float] = (0.0, -0.05, 0.20)
    """World position of the remote centre of motion (the PSM base frame origin)."""
    rcm_rpy: tuple[float, float, float] = (0.0, 0.0, -1.5707963267948966)
    """World orientation of the base frame as roll-pitch-yaw (rad)."""


POSE_OPTIONS = ("rotation_gain", "max_tool_angular_speed")
"""The PSMConfig fields only pose control reads."""


def pose_option_errors(cfg: PSMConfig, prefix: str = "robot.") -> list[str]:
    """One line per bad pose-control option of `cfg` (the project's option-check wording)."""
    names = {f"--{prefix}{n.replace('_', '-')}" for n in POSE_OPTIONS}
    return [e for e in option_errors(cfg, prefix) if e.split(":", 1)[0] in names]


TOOL_FROM_DH = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
"""Rotation from the last DH frame to the tool frame. The tool frame's z runs from the tip back
up the jaw (along the shaft, away from the tissue, with the wrist straight), its x along the
wrist-yaw axis: the frame the simulated tool body is built in (`sim.scene`)."""


def check_rotation(rot: np.ndarray, name: str = "rotation") -> np.ndarray:
    """A finite, orthonormal, right-handed 3x3 matrix (to 1e-6), as float64."""
    r = np.asarray(rot, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"{name}: expected a 3x3 rotation matrix, got shape {r.shape}")
    if not np.isfinite(r).all():
        raise ValueError(f"{name}: contains NaN or infinity")
    if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0:
        raise ValueError(f"{name}: not a rotation matrix (orthonormal, determinant +1)")
    return r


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
        errors = pose_option_errors(self.config)
        if errors:
            raise ValueError(errors[0])
        self.base = np.eye(4)
        self.base[:3, :3] = rpy_matrix(self.config.rcm_rpy)
        self.base[:3, 3] = self.config.rcm_position
        self.lower = JOINT_LOWER.copy()
        self.upper = JOINT_UPPER.copy()
        self.vel_max = JOINT_VEL_MAX.copy()
        self._rot = tuple(tuple(float(v) for v in row) for row in self.base[:3, :3])
        self._origin = tuple(float(v) for v in self.base[:3, 3])
        self._wrist_key: tuple[float, float, float] | None = None
        self._wrist_u = (0.0, 0.0, 0.0)

    def _wrist_point(self, q3: float, q4: float, q5: float) -> tuple[float, float, float]:
        """Tip position in the insertion frame (joint 3's) for these wrist joints (cached)."""
        key = (q3, q4, q5)
        if key != self._wrist_key:
            t = np.eye(4)
            for qi, (alpha, a, theta0, d0, _) in zip(key, DH_TABLE[3:], strict=True):
                t = t @ _mdh(alpha, a, theta0 + qi, d0)
            u = t[:3, 3] + t[:3, 2] * L_TIP
            self._wrist_key, self._wrist_u = key, (float(u[0]), float(u[1]), float(u[2]))
        return self._wrist_u

    def tip_and_jacobian_base(
        self, q: np.ndarray
    ) -> tuple[tuple[float, float, float], tuple[tuple[float, float, float], ...]]:
        """Closed-form tip position and Jacobian columns of joints 0-2, in the base (RCM) frame.

        The first three DH rows fix the structure: yaw and pitch axes through the RCM, then the
        insertion along the shaft; the wrist only sets a constant point in the shaft frame.
        `q` must already be a checked 6-vector.
        """
        q0, q1, q2, q3, q4, q5 = q.tolist()
        ux, uy, uz = self._wrist_point(q3, q4, q5)
        s0, c0, s1, c1 = math.sin(q0), math.cos(q0), math.sin(q1), math.cos(q1)
        r = L_RCC - q2
        px = -ux * s0 * s1 - uy * c0 + uz * s0 * c1 - r * s0 * c1
        py = -ux * c1 - uz * s1 + r * s1
        pz = ux * s1 * c0 - uy * s0 - uz * c0 * c1 + r * c0 * c1
        # Revolute columns z_i x (p - o_i) with o_0 = o_1 = RCM; the prismatic column is z_2.
        j0 = (-pz, 0.0, px)
        j1 = (s0 * py, c0 * pz - s0 * px, -c0 * py)
        j2 = (s0 * c1, -s1, -c0 * c1)
        return (px, py, pz), (j0, j1, j2)

    def base_to_world(self, p: tuple[float, float, float]) -> tuple[float, float, float]:
        (a, b, c), (d, e, f), (g, h, i) = self._rot
        o = self._origin
        x, y, z = p
        return (
            a * x + b * y + c * z + o[0],
            d * x + e * y + f * z + o[1],
            g * x + h * y + i * z + o[2],
        )

    def world_to_base(self, p: np.ndarray) -> tuple[float, float, float]:
        (a, b, c), (d, e, f), (g, h, i) = self._rot
        x, y, z = (
            float(p[0]) - self._origin[0],
            float(p[1]) - self._origin[1],
            float(p[2]) - self._origin[2],
        )
        return (a * x + d * y + g * z, b * x + e * y + h * z, c * x + f * y + i * z)

    def check_joints(self, q: np.ndarray) -> np.ndarray:
        if (
            type(q) is np.ndarray
            and q.dtype == np.float64
            and q.shape == (6,)
            and math.isfinite(sum(q.tolist()))
        ):
            return q  # the per-step fast path; anything else gets the full check below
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
        """World tip position, in closed form (equals `forward(q)` to float64 rounding)."""
        q = self.check_joints(q)
        return np.array(self.base_to_world(self.tip_and_jacobian_base(q)[0]))

    def position_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Analytic 3x6 Jacobian of the tip position with respect to the joints: the closed
        form for the yaw/pitch/insertion columns, the DH frame products for the wrist."""
        jac = self.position_jacobian_dh(q)
        q = self.check_joints(q)
        _, cols = self.tip_and_jacobian_base(q)
        jac[:, :3] = self.base[:3, :3] @ np.array(cols).T
        return jac

    def position_jacobian_dh(self, q: np.ndarray) -> np.ndarray:
        """The Jacobian from the generic frame products (all six columns)."""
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

    # -- full pose (opt-in: the translation-only paths above do not use it) -------------------
    def tool_rotation(self, q: np.ndarray) -> np.ndarray:
        """World rotation of the tool frame (`TOOL_FROM_DH` after the last DH frame)."""
        return self.link_frames(q)[-1][:3, :3] @ TOOL_FROM_DH

    def tool_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World tip position and tool-frame rotation for all six joints."""
        frames = self.link_frames(q)
        return frames[-1][:3, 3].copy(), frames[-1][:3, :3] @ TOOL_FROM_DH

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric 6x6 Jacobian in the world frame: rows 0-2 the tip's linear velocity,
        rows 3-5 the tool's angular velocity, per unit joint velocity."""
        frames = self.link_frames(q)
        p = frames[-1][:3, 3]
        jac = np.zeros((6, 6))
        for i, (_, _, _, _, kind) in enumerate(DH_TABLE):
            z, o = frames[i][:3, 2], frames[i][:3, 3]
            if kind == "R":
                jac[:3, i] = np.cross(z, p - o)
                jac[3:, i] = z
            else:
                jac[:3, i] = z
        return jac

    def shaft_rcm_distance(self, q: np.ndarray) -> float:
        """Distance (m) from the remote centre of motion to the instrument shaft's axis."""
        frame = self.link_frames(q)[3]
        axis, offset = frame[:3, 2], self.base[:3, 3] - frame[:3, 3]
        return float(np.linalg.norm(offset - axis * (offset @ axis)))


@dataclass
class ResolvedRateController:
    """Damped least squares on the position Jacobian, with velocity and joint-limit handling.

    The original always saturated its fastest joint; here the whole joint-velocity vector is
    scaled so that no joint exceeds its limit, which keeps the tool moving in a straight line.
    """

    psm: PSM

    def _fast(self) -> bool:
        cfg = self.psm.config
        return tuple(cfg.controlled_joints) == (0, 1, 2)

    def joint_velocity(self, q: np.ndarray, target: np.ndarray) -> np.ndarray:
        q = self.psm.check_joints(q)
        if self._fast():
            qdot = self._joint_velocity_closed_form(q, target)
            if qdot is not None:
                return np.array([qdot[0], qdot[1], qdot[2], 0.0, 0.0, 0.0])
        return self._joint_velocity_generic(q, target)

    def _joint_velocity_closed_form(
        self, q: np.ndarray, target: np.ndarray
    ) -> tuple[float, float, float] | None:
        """The same damped least squares in the base frame with scalar maths (3 x 3 system).

        DLS is invariant to the base rotation R (J = R J0 gives J^T (J J^T + l^2 I)^-1 v =
        J0^T (J0 J0^T + l^2 I)^-1 R^T v). Returns None when a joint sits at a limit and is
        pushed outward: the generic path then re-solves without it.
        """
        psm, cfg = self.psm, self.psm.config
        p, (j0, j1, j2) = psm.tip_and_jacobian_base(q)
        tx, ty, tz = psm.world_to_base(target)
        vx, vy, vz = cfg.gain * (tx - p[0]), cfg.gain * (ty - p[1]), cfg.gain * (tz - p[2])
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed == 0.0:
            return (0.0, 0.0, 0.0)
        if speed > cfg.max_tool_speed:
            k = cfg.max_tool_speed / speed
            vx, vy, vz = vx * k, vy * k, vz * k
        lam2 = cfg.damping**2
        # A = J J^T + lam2 I (symmetric), solved by its adjugate.
        a00 = j0[0] * j0[0] + j1[0] * j1[0] + j2[0] * j2[0] + lam2
        a11 = j0[1] * j0[1] + j1[1] * j1[1] + j2[1] * j2[1] + lam2
        a22 = j0[2] * j0[2] + j1[2] * j1[2] + j2[2] * j2[2] + lam2
        a01 = j0[0] * j0[1] + j1[0] * j1[1] + j2[0] * j2[1]
        a02 = j0[0] * j0[2] + j1[0] * j1[2] + j2[0] * j2[2]
        a12 = j0[1] * j0[2] + j1[1] * j1[2] + j2[1] * j2[2]
        c00 = a11 * a22 - a12 * a12
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        c11 = a00 * a22 - a02 * a02
        c12 = a01 * a02 - a00 * a12
        c22 = a00 * a11 - a01 * a01
        det = a00 * c00 + a01 * c01 + a02 * c02
        yx = (c00 * vx + c01 * vy + c02 * vz) / det
        yy = (c01 * vx + c11 * vy + c12 * vz) / det
        yz = (c02 * vx + c12 * vy + c22 * vz) / det
        qd = [j[0] * yx + j[1] * yy + j[2] * yz for j in (j0, j1, j2)]
        lo, hi, ql = psm.lower.tolist(), psm.upper.tolist(), q.tolist()
        for i in range(3):
            if (ql[i] <= lo[i] + 1e-9 and qd[i] < 0) or (ql[i] >= hi[i] - 1e-9 and qd[i] > 0):
                return None
        vm = psm.vel_max.tolist()
        ratio = max(abs(qd[0]) / vm[0], abs(qd[1]) / vm[1], abs(qd[2]) / vm[2])
        if ratio > 1.0:
            qd = [v / ratio for v in qd]
        return (qd[0], qd[1], qd[2])

    def _joint_velocity_generic(self, q: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Any set of controlled joints, with the re-solve around joints at their limits."""
        cfg = self.psm.config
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
        if self._fast():
            q = self.psm.check_joints(q)
            qd = self._joint_velocity_closed_form(q, target)
            if qd is not None:
                out = q.tolist()
                lo, hi = self.psm.lower.tolist(), self.psm.upper.tolist()
                for i in range(3):
                    out[i] = min(max(out[i] + qd[i] * dt, lo[i]), hi[i])
                return np.array(out)
        qdot = self.joint_velocity(q, target)
        return np.clip(q + qdot * dt, self.psm.lower, self.psm.upper)

    # -- pose control (opt-in) ------------------------------------------------------------------
    def pose_error(
        self, q: np.ndarray, position: np.ndarray, rotation: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(target - tip position, axis-angle of target @ current^T) in the world frame."""
        p, rot = self.psm.tool_pose(q)
        target = check_rotation(rotation, "target rotation")
        return np.asarray(position, dtype=np.float64) - p, rotation_vector(target @ rot.T)

    def pose_joint_velocity(
        self, q: np.ndarray, position: np.ndarray, rotation: np.ndarray
    ) -> np.ndarray:
        """Joint velocities (all six joints) toward a target tip position and tool rotation.

        Damped least squares on the 6-D twist: the linear part is `gain` times the position
        error capped at `max_tool_speed`, the angular part the rotation gain times the
        axis-angle error capped at the angular speed limit. Joints at a limit and pushed
        outward are frozen and the rest re-solved; the whole vector is then scaled so that no
        joint exceeds its velocity limit (the twist keeps its direction). The remote centre of
        motion needs no constraint: every joint motion of the PSM keeps it.
        """
        psm, cfg = self.psm, self.psm.config
        q = psm.check_joints(q)
        rot_gain, max_w = cfg.pose_gains()
        dp, dw = self.pose_error(q, position, rotation)
        v, w = cfg.gain * dp, rot_gain * dw
        speed, wspeed = float(np.linalg.norm(v)), float(np.linalg.norm(w))
        if speed > cfg.max_tool_speed:
            v *= cfg.max_tool_speed / speed
        if wspeed > max_w:
            w *= max_w / wspeed
        twist = np.concatenate([v, w])
        qdot = np.zeros(6)
        if not twist.any():
            return qdot
        jac = psm.jacobian(q)
        lam2 = cfg.damping**2
        active = list(range(6))
        for _ in range(7):
            if not active:
                break
            j = jac[:, active]
            sol = j.T @ np.linalg.solve(j @ j.T + lam2 * np.eye(6), twist)
            qdot[:] = 0.0
            qdot[active] = sol
            blocked = [
                i
                for i in active
                if (q[i] <= psm.lower[i] + 1e-9 and qdot[i] < 0)
                or (q[i] >= psm.upper[i] - 1e-9 and qdot[i] > 0)
            ]
            if not blocked:
                break
            active = [i for i in active if i not in blocked]
        ratio = float(np.max(np.abs(qdot) / psm.vel_max))
        if ratio > 1.0:
            qdot /= ratio
        return qdot

    def pose_step(
        self, q: np.ndarray, position: np.ndarray, rotation: np.ndarray, dt: float
    ) -> np.ndarray:
        """One control period of pose control: new joint positions, inside the limits."""
        qdot = self.pose_joint_velocity(q, position, rotation)
        return np.clip(self.psm.check_joints(q) + qdot * dt, self.psm.lower, self.psm.upper)

    def pose_inverse_kinematics(
        self,
        position: np.ndarray,
        rotation: np.ndarray,
        q0: np.ndarray | None = None,
        iters: int = 500,
        tol: float = 1e-6,
        angle_tol: float = 1e-5,
    ) -> np.ndarray:
        """Joints (within the limits) that put the tip at `position` with the tool at
        `rotation`, by damped Newton steps from `q0` (default: home). Where the pose is out of
        reach it returns the closest joints it found; check `pose_error` on the result."""
        q = np.array(self.psm.config.home if q0 is None else q0, dtype=np.float64)
        q = self.psm.check_joints(q).copy()
        position = np.asarray(position, dtype=np.float64)
        lam2 = 1e-6
        for _ in range(iters):
            dp, dw = self.pose_error(q, position, rotation)
            if np.linalg.norm(dp) < tol and np.linalg.norm(dw) < angle_tol:
                break
            err = np.concatenate([dp, dw])
            j = self.psm.jacobian(q)
            dq = j.T @ np.linalg.solve(j @ j.T + lam2 * np.eye(6), err)
            big = float(np.max(np.abs(dq)))
            if big > 0.2:  # keep each step where the linearisation holds
                dq *= 0.2 / big
            q += dq
            q = np.clip(q, self.psm.lower, self.psm.upper)
        return q

    def inverse_kinematics(
        self, target: np.ndarray, q0: np.ndarray | None = None, iters: int = 300, tol: float = 1e-5
    ) -> np.ndarray:
        """Joints that put the tip at `target` (within the limits), by iterating the controller."""
        q = np.array(self.psm.config.home if q0 is None else q0, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        fast = self._fast()
        for _ in range(iters):
            if fast:
                p, cols = self.psm.tip_and_jacobian_base(self.psm.check_joints(q))
                err = target - np.array(self.psm.base_to_world(p))
                if np.linalg.norm(err) < tol:
                    break
                j = self.psm.base[:3, :3] @ np.array(cols).T
            else:
                err = target - self.psm.tip_position(q)
                if np.linalg.norm(err) < tol:
                    break
                j = self.psm.position_jacobian(q)[:, list(self.psm.config.controlled_joints)]
            dq = j.T @ np.linalg.solve(j @ j.T + 1e-6 * np.eye(3), err)
            q[list(self.psm.config.controlled_joints)] += dq
            q = np.clip(q, self.psm.lower, self.psm.upper)
        return q
