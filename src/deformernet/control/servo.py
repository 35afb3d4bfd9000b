"""Shape servoing: observe -> predict a tool displacement -> move -> observe, until the goal.

The loop talks to the world only through the `Robot` and `Camera` protocols, so the same code
drives the simulator and a real arm. A pose policy's steps also turn the tool (a rotation per
step, capped at `MAX_ROTATION`) on a robot that can (`robots.interface.rotation_refusal`). A
policy with `arms` 2 moves two tools together, each step one displacement per arm, on a robot
with `move_tools` (`robots.interface.two_arm_refusal`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, Protocol

import numpy as np

from deformernet.config import COUNT, TIME_S, Range
from deformernet.control.fine import BroydenJacobian, FinePhaseConfig, ShapeFeature, dls_step
from deformernet.geometry import chamfer_mm, chamfer_paper, check_cloud, resample_cloud
from deformernet.geometry.rotation import rotation_matrix, rotation_vector
from deformernet.geometry.validation import check_object_cloud
from deformernet.robots.interface import (
    Camera,
    Robot,
    arms_reversed,
    rotation_refusal,
    two_arm_refusal,
)


@dataclass
class ServoConfig:
    """Stop rules and execution limits (the original's values by default, docs/design.md 6)."""

    success_chamfer_paper: Annotated[float, Range(gt=0, le=10)] = 0.2
    """Stop with success once chamfer_paper(goal, current) falls below this."""
    min_action: Annotated[float, Range(ge=0, le=1)] = 0.005
    """No progress: every axis of the predicted displacement is at most this (m)."""
    patience: Annotated[int, Range(ge=1, le=10_000)] = 3
    """No progress: chamfer_paper has not improved for this many steps."""
    max_steps: Annotated[int, COUNT] = 20
    time_limit_s: Annotated[float, TIME_S] = 120.0
    """Wall-clock limit for one episode."""
    move_time_limit_s: Annotated[float, TIME_S] = 1.5
    """Each action is executed until within the controller tolerance or this long (sim time)."""
    max_action: Annotated[float, Range(gt=0, le=1)] = 0.1
    """Each predicted displacement is clipped per axis to this (m), a safety bound."""
    cloud_points: Annotated[int, Range(ge=64, le=1_000_000)] = 1024
    blocked_shrink: Annotated[float, Range(gt=0, le=1)] = 0.5
    """Two arms: after a move the arms' clearance blocked, the next move is scaled by this,
    compounding while moves stay blocked (0.5: half, then a quarter, ...), so that the loop
    tries a shorter move instead of repeating the blocked one from the same observation;
    1 repeats it unchanged."""
    fine: FinePhaseConfig = field(default_factory=FinePhaseConfig)
    """The fine phase near the goal (`control.fine`; every option off by default)."""


@dataclass
class EpisodeRecord:
    """Everything one servo episode did, for metrics, plots and videos.

    In a two-arm episode each action and tool position has a leading arm axis, (2, 3), arm 0's
    row first."""

    clouds: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    tool_path: list[np.ndarray] = field(default_factory=list)
    chamfer_paper: list[float] = field(default_factory=list)
    chamfer_mm: list[float] = field(default_factory=list)
    phases: list[str] = field(default_factory=list)
    """Per action: "coarse", "fine" (made in the fine phase) or "return" (back to the best
    observation's tool position, `FinePhaseConfig.return_to_best`)."""
    rotations: list[np.ndarray] = field(default_factory=list)
    """Per action, the tool's turn as commanded, clipped (axis-angle, rad, world frame; zeros
    for a move without one); empty in an episode whose policy never turned the tool."""
    blocked: list[bool] = field(default_factory=list)
    """Per action of a two-arm episode, whether the arms' clearance stopped (or refused) the
    move (`robots.interface.ToolsMove.blocked`); empty with one arm."""
    stop_reason: str = ""
    success: bool = False
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def arms(self) -> int:
        """Tools the episode moved: 2 when its tool positions have an arm axis, else 1."""
        return 2 if self.tool_path and np.ndim(self.tool_path[0]) == 2 else 1

    @property
    def fine_steps(self) -> int:
        return self.phases.count("fine")

    def summary(self) -> dict[str, Any]:
        return {
            "initial_chamfer_paper": self.chamfer_paper[0],
            "final_chamfer_paper": self.chamfer_paper[-1],
            "initial_chamfer_mm": self.chamfer_mm[0],
            "final_chamfer_mm": self.chamfer_mm[-1],
            "steps": self.steps,
            "fine_steps": self.fine_steps,
            "seconds": self.seconds,
            "stop_reason": self.stop_reason,
            "success": self.success,
        }


RETURN_MOVES = 4
"""Moves at most in a return to the best observation's tool position (`ShapeServo._return_to`)."""

MAX_ROTATION = math.radians(30.0)
"""Largest turn of the tool in one step (rad; `models.rotation.MAX_STEP_ROTATION`): a policy's
rotation is clipped to it, axis kept, as its translation is to `max_action`."""
MIN_ROTATION = math.radians(1.0)
"""A step turning the tool by more than this (rad; the simulated controller's default angle
tolerance) is not small, whatever its translation (the `min_action` stop)."""

PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class StepObserver(Protocol):
    """Watches an episode (e.g. `evaluation.view.StepViewer`); the loop never depends on it."""

    def start(self, goal: np.ndarray) -> None:
        """A new episode towards `goal` (the resampled goal cloud) begins."""
        ...

    def step(
        self,
        i: int,
        cloud: np.ndarray,
        action: np.ndarray | None,
        tool: np.ndarray,
        chamfer: float,
    ) -> None:
        """Observation `i` (0 = before any move): the cloud, the displacement that led to it
        (None at 0), the tool position and chamfer_mm to the goal."""
        ...


def check_policy(policy: Any) -> Any:
    """A policy is an object with `set_goal`/`predict` (goal encoded once) or a callable."""
    if not (callable(policy) or hasattr(policy, "predict")):
        raise TypeError("policy: needs predict(current) with set_goal(goal), or a callable")
    return policy


def encodes_goal(policy: Any) -> bool:
    return hasattr(policy, "set_goal") and hasattr(policy, "predict")


def policy_action(policy: Any, current: np.ndarray, goal: np.ndarray | None) -> Any:
    """One raw action from either kind of policy (the goal was given to `set_goal` before): a
    displacement, or a pose policy's (translation, rotation) pair (`models.policy.PoseStep`)."""
    return policy.predict(current) if encodes_goal(policy) else policy(current, goal)


def policy_arms(policy: Any) -> int:
    """The tools a policy moves: its `arms` (1 or 2), 1 when it declares none."""
    arms = getattr(policy, "arms", 1)
    if isinstance(arms, bool) or arms not in (1, 2):
        raise ValueError(f"policy: arms must be 1 or 2, got {arms!r}")
    return int(arms)


def is_pose_step(action: Any) -> bool:
    """A (translation, 3x3 rotation) pair, as a pose policy returns, not one displacement."""
    return isinstance(action, tuple) and len(action) == 2 and np.shape(action[1]) == (3, 3)


def clip_turn(rotvec: np.ndarray, max_angle: float = MAX_ROTATION) -> np.ndarray:
    """An axis-angle vector (rad) with its angle capped at `max_angle`, axis kept."""
    angle = float(np.linalg.norm(rotvec))
    return rotvec * (max_angle / angle) if angle > max_angle else rotvec


class ToolTargetOracle:
    """Scripted `ServoPolicy` (simulation only): step the tool towards `target`, the tool
    position that made the goal, clipped per axis to `max_step`; the clouds are not looked at.

    The `oracle` entry of `models.policy.POLICIES`: the ceiling a learned policy is compared to.
    """

    def __init__(self, robot: Robot, max_step: float = 0.03) -> None:
        self.robot = robot
        self.max_step = float(max_step)
        self.target: np.ndarray | None = None

    def set_goal(self, goal: object) -> None:
        """The goal cloud is not used; set `target` (the goal's tool position) instead."""

    def predict(self, current: object) -> np.ndarray:
        """Clipped displacement (3,) in metres from the tool to `target`."""
        if self.target is None:
            raise RuntimeError("ToolTargetOracle: target (the goal's tool position) is not set")
        step = np.asarray(self.target, dtype=np.float64) - self.robot.tool_position()
        return np.clip(step, -self.max_step, self.max_step)

    def __call__(self, current: object, goal: object) -> np.ndarray:
        return self.predict(current)


def observe_cloud(camera: Camera, points: int) -> np.ndarray:
    """The camera's object cloud, validated and FPS'd to the network's size."""
    raw = check_cloud(camera.object_cloud(), "camera cloud", min_points=16)
    return resample_cloud(raw, points)


class ShapeServo:
    """Run the closed loop with any policy: an object with `set_goal`/`predict` (the goal is
    encoded once) or a plain callable `policy(current, goal) -> dx`."""

    def __init__(
        self,
        policy: Any,
        robot: Robot,
        camera: Camera,
        config: ServoConfig | None = None,
        observer: StepObserver | None = None,
    ) -> None:
        self.policy = check_policy(policy)
        self.robot = robot
        self.camera = camera
        self.config = config or ServoConfig()
        self.observer = observer
        """Told about every episode start and observation (a live 3D view); None: nothing."""
        self.arms = policy_arms(self.policy)
        """2: the policy moves two tools, each step (2, 3) displacements (`robot.move_tools`)."""

    def predict(self, current: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The policy's move for `current` towards `goal` (m), checked: three finite values
        ((2, 3) for a two-arm policy)."""
        return self.predict_step(current, goal)[0]

    def predict_step(
        self, current: np.ndarray, goal: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The policy's move and, from a pose policy, its turn (axis-angle, rad; else None),
        checked: a finite 3D displacement (one per arm, (2, 3), for a two-arm policy) and a
        finite rotation matrix."""
        action = policy_action(self.policy, current, goal)
        turn = None
        if is_pose_step(action):
            action, rotation = action
            rotation = np.asarray(rotation, dtype=np.float64)
            if not np.isfinite(rotation).all():
                raise ValueError(f"policy: returned a non-finite rotation {rotation.tolist()}")
            off = np.abs(rotation.T @ rotation - np.eye(3)).max()
            if off > 1e-5 or np.linalg.det(rotation) < 0:
                raise ValueError("policy: returned a matrix that is not a rotation (orthonormal)")
            turn = rotation_vector(rotation)
        if self.arms == 2:
            if turn is not None:
                raise ValueError("policy: returned a rotation; two arms move in translation only")
            dx = np.asarray(action, dtype=np.float64)
            if dx.shape != (2, 3):
                raise ValueError(
                    f"policy: returned shape {dx.shape}, expected (2, 3): one displacement per arm"
                )
            if not np.isfinite(dx).all():
                raise ValueError(f"policy: returned a non-finite displacement {dx.tolist()}")
            if getattr(self.policy, "orders_arms_by_position", False) and arms_reversed(
                self._tools()
            ):
                dx = dx[::-1].copy()  # the head's rows follow the tools' places, not the arms
            return dx, turn
        dx = np.asarray(action, dtype=np.float64).reshape(-1)
        if dx.shape != (3,):
            raise ValueError(f"policy: returned {dx.size} values, expected a 3D displacement")
        if not np.isfinite(dx).all():
            raise ValueError(f"policy: returned a non-finite displacement {dx.tolist()}")
        return dx, turn

    def _observe(self, timings: dict[str, float]) -> np.ndarray:
        t = time.perf_counter()
        cloud = observe_cloud(self.camera, self.config.cloud_points)
        timings["observe_s"] += time.perf_counter() - t
        return cloud

    def run(
        self,
        goal_cloud: np.ndarray,
        on_observation: Callable[[EpisodeRecord], None] | None = None,
    ) -> EpisodeRecord:
        """Servo to `goal_cloud`; `on_observation(record)` runs after every observation (videos).

        Below `fine.switch` x the tolerance the fine phase's options apply (`control.fine`):
        the network's move blended with a Jacobian step, shrunk with the error, and stop rules
        on the chamfer achieved; with every option off (the default) each step is the coarse
        one: predict, stop if every axis is under `min_action`, clip, move.

        A pose policy's step also turns the tool: the rotation is clipped to `MAX_ROTATION`,
        scaled with the translation in the fine phase, recorded in `rotations`, and a step is
        small only if it turns the tool by at most `MIN_ROTATION` too. A policy that declares
        `rotates` on a robot that cannot turn is refused (ValueError, one line) before any move.

        A two-arm policy (`arms` 2) moves both tools together with `robot.move_tools`: the same
        stop rules over both arms' displacements, each clipped per axis to `max_action`, and
        both recorded (a leading arm axis). A move the arms' clearance blocks is recorded in
        `blocked` and counts as a step that did not improve; the next move is shrunk by
        `blocked_shrink` (compounding while blocked) rather than repeated. A robot without
        `move_tools` is refused (ValueError, one line) before any move; two arms move in
        translation only.
        """
        cfg, fine = self.config, self.config.fine
        tol = cfg.success_chamfer_paper
        goal = resample_cloud(check_object_cloud(goal_cloud, "goal cloud"), cfg.cloud_points)
        rotates = bool(getattr(self.policy, "rotates", False))
        if self.arms == 2:  # before any move
            self._check_two_arms(rotates)
        if rotates:  # before any move
            self._check_can_rotate()
        if hasattr(self.policy, "set_goal"):
            self.policy.set_goal(goal)
        if self.observer is not None:
            self.observer.start(goal)
        rec = EpisodeRecord()
        timings = {"observe_s": 0.0, "policy_s": 0.0, "move_s": 0.0}
        t0 = time.perf_counter()
        best, since_best = np.inf, 0
        feature = ShapeFeature(goal, fine.jacobian_anchors) if fine.jacobian_weight > 0 else None
        cols = 3 * self.arms
        jacobian = BroydenJacobian(feature.target.size, cols) if feature is not None else None
        features: list[np.ndarray] = []
        # with a policy that `rotates`, the tool's rotation at each observation where the robot
        # tells it: a return turns back to the best observation's
        orientation = getattr(self.robot, "tool_rotation", None) if rotates else None
        orientations: list[np.ndarray] = []

        def record(cloud: np.ndarray) -> None:
            rec.clouds.append(cloud)
            rec.tool_path.append(self._tools())
            if callable(orientation):
                orientations.append(np.asarray(orientation(), dtype=np.float64))
            rec.chamfer_paper.append(chamfer_paper(goal, cloud))
            rec.chamfer_mm.append(chamfer_mm(goal, cloud))
            if feature is not None:
                features.append(feature(cloud))
            if self.observer is not None:
                action = rec.actions[-1] if rec.actions else None
                i = len(rec.clouds) - 1
                self.observer.step(i, cloud, action, rec.tool_path[-1], rec.chamfer_mm[-1])
            if on_observation is not None:
                on_observation(rec)

        record(self._observe(timings))
        blocked = False  # the last move was stopped by the arms' clearance (two arms)
        shrink = 1.0  # cfg.blocked_shrink ** (blocked moves in a row)
        while True:
            cp = rec.chamfer_paper[-1]
            if cp < tol * fine.aim:
                rec.stop_reason = "success"
                break
            in_fine = fine.active(cp, tol)
            by_chamfer = in_fine and fine.chamfer_stop
            improved = fine.improved(cp, best) if by_chamfer else cp < best - 1e-6
            if improved and not blocked:
                best, since_best = cp, 0
            else:
                since_best += 1
            # once under the tolerance (fine.aim < 1), a move that does not improve ends the
            # loop: its shape cannot always be undone by moving back (friction with the table)
            patience = fine.patience if by_chamfer else cfg.patience
            if since_best >= (1 if best < tol else patience):
                rec.stop_reason = "no_progress_chamfer"
                break
            if rec.steps >= cfg.max_steps:
                rec.stop_reason = "step_limit"
                break
            if time.perf_counter() - t0 > cfg.time_limit_s:
                rec.stop_reason = "time_limit"
                break
            t = time.perf_counter()
            try:
                dx, turn = self.predict_step(rec.clouds[-1], goal)
                if in_fine and jacobian is not None and feature is not None:
                    dx = self._jacobian_blend(dx, jacobian, feature.target - features[-1])
            except (ValueError, FloatingPointError) as exc:  # LinAlgError is a ValueError
                rec.stop_reason = f"policy_error: {exc}"
                break
            finally:
                timings["policy_s"] += time.perf_counter() - t
            small_turn = turn is None or float(np.linalg.norm(turn)) <= MIN_ROTATION
            if small_turn and np.all(
                np.abs(dx) <= (fine.min_move if by_chamfer else cfg.min_action)
            ):
                rec.stop_reason = "no_progress_small_action"
                break
            if in_fine:
                scale = fine.step_scale(cp, tol)
                dx = dx * scale
                turn = None if turn is None else turn * scale
            shrink = shrink * cfg.blocked_shrink if blocked else 1.0
            dx = np.clip(dx, -cfg.max_action, cfg.max_action) * shrink
            turn = None if turn is None else clip_turn(turn)
            blocked = self._move(dx, "fine" if in_fine else "coarse", rec, timings, turn)
            record(self._observe(timings))
            if jacobian is not None:  # the move as made (the tool may fall short of dx)
                jacobian.update(rec.tool_path[-1] - rec.tool_path[-2], features[-1] - features[-2])
        back_to = self._back_to_best(rec)
        if back_to is not None:
            turned = bool(rec.rotations) and len(orientations) == len(rec.clouds)
            rotation = orientations[back_to] if turned else None
            self._return_to(rec.tool_path[back_to], rec, timings, rotation)
            record(self._observe(timings))
        rec.success = bool(rec.chamfer_paper[-1] < tol)
        if rec.success:
            rec.stop_reason = "success"
        rec.seconds = time.perf_counter() - t0
        rec.timings = timings
        return rec

    def _back_to_best(self, rec: EpisodeRecord) -> int | None:
        """The best observation's index when the episode ends by moving back to it (else
        None): one under the tolerance that a later move lost (`fine.aim` < 1 servoes past
        the tolerance), or, with `fine.return_to_best`, a fine-phase one when the loop
        stopped for want of progress."""
        tol, fine = self.config.success_chamfer_paper, self.config.fine
        i = int(np.argmin(rec.chamfer_paper))
        if i == len(rec.clouds) - 1 or rec.stop_reason == "success":
            return None
        best = rec.chamfer_paper[i]
        lost = best < tol <= rec.chamfer_paper[-1]
        stalled = rec.stop_reason.startswith("no_progress") and fine.active(best, tol)
        return i if lost or (fine.return_to_best and stalled) else None

    def _return_to(
        self,
        target: np.ndarray,
        rec: EpisodeRecord,
        timings: dict,
        rotation: np.ndarray | None = None,
    ) -> None:
        """Move the tool back to `target` (a position it had), re-aiming from where each move
        ends until every axis is within `fine.min_move` (at most `RETURN_MOVES` moves): one
        long move lands only as close as the arm's controller takes it (a third of the move
        on the simulated arm), too far off for a shape that was within a 3 mm tolerance.
        With `rotation` (the tool's rotation there) each move also turns the tool back to it,
        until within `MIN_ROTATION`."""
        cfg = self.config
        target = np.asarray(target, dtype=np.float64)
        for _ in range(RETURN_MOVES):
            back = target - self._tools()
            turn = None if rotation is None else clip_turn(self._turn_to(rotation))
            dx = np.clip(back, -cfg.max_action, cfg.max_action)
            blocked = self._move(dx, "return", rec, timings, turn)
            there = np.all(np.abs(target - self._tools()) <= cfg.fine.min_move)
            if rotation is not None:
                there = there and float(np.linalg.norm(self._turn_to(rotation))) <= MIN_ROTATION
            if there or blocked:
                break

    def _turn_to(self, rotation: np.ndarray) -> np.ndarray:
        """The world-frame turn (axis-angle, rad) from the tool's rotation to `rotation`."""
        now = np.asarray(self.robot.tool_rotation(), dtype=np.float64)  # type: ignore[attr-defined]
        return rotation_vector(rotation @ now.T)

    def _tools(self) -> np.ndarray:
        """The tool position (3,), or both tools' (2, 3) in a two-arm episode."""
        if self.arms == 2:
            return np.asarray(self.robot.tool_positions(), dtype=np.float64)  # type: ignore[attr-defined]
        return np.asarray(self.robot.tool_position(), dtype=np.float64)

    def _check_two_arms(self, rotates: bool) -> None:
        """ValueError in one line when a two-arm policy cannot run here: it also turns the
        tools, or the robot cannot move two (its `two_arm_refusal` line)."""
        if rotates:
            raise ValueError(
                "policy moves two arms and turns the tools: two arms move in translation only"
            )
        reason = two_arm_refusal(self.robot)
        if reason is not None:
            raise ValueError(f"policy moves two arms, robot cannot: {reason}")

    def _check_can_rotate(self) -> None:
        """ValueError with the robot's one line when it cannot turn its tool."""
        reason = rotation_refusal(self.robot)
        if reason is not None:
            raise ValueError(f"policy turns the tool, robot cannot: {reason}")

    def _move(
        self,
        dx: np.ndarray,
        phase: str,
        rec: EpisodeRecord,
        timings: dict,
        turn: np.ndarray | None = None,
    ) -> bool:
        """Make one move (with `turn`, axis-angle rad, also the tool's rotation; with two arms,
        both tools' (2, 3) move) and record it; True when the arms' clearance blocked it."""
        t = time.perf_counter()
        if self.arms == 2:
            moved = self.robot.move_tools(dx, self.config.move_time_limit_s)  # type: ignore[attr-defined]
            timings["move_s"] += time.perf_counter() - t
            rec.actions.append(dx)
            rec.phases.append(phase)
            rec.blocked.append(bool(moved.blocked))
            return bool(moved.blocked)
        if turn is None:
            self.robot.move_tool(dx, self.config.move_time_limit_s)
        else:
            self._check_can_rotate()
            self.robot.move_tool(dx, self.config.move_time_limit_s, rotation=rotation_matrix(turn))
        timings["move_s"] += time.perf_counter() - t
        rec.actions.append(dx)
        rec.phases.append(phase)
        if turn is not None and not rec.rotations:  # the first turn: earlier moves made none
            rec.rotations = [np.zeros(3) for _ in rec.actions[:-1]]
        if turn is not None or rec.rotations:
            rec.rotations.append(np.zeros(3) if turn is None else turn)
        return False

    def _jacobian_blend(
        self, dx: np.ndarray, jacobian: BroydenJacobian, error: np.ndarray
    ) -> np.ndarray:
        """The network's move blended with the damped least-squares step on the episode's
        Jacobian (the network's alone until `jacobian_min_moves` moves have updated it)."""
        fine = self.config.fine
        if jacobian.updates < fine.jacobian_min_moves:
            return dx
        step = dls_step(jacobian.J, error, fine.jacobian_damping).reshape(dx.shape)
        step = np.clip(step, -fine.jacobian_max_step, fine.jacobian_max_step)
        w = fine.jacobian_weight
        return (1.0 - w) * dx + w * step
