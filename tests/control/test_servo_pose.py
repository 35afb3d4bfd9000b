"""The servo loop with the tool's rotation: pose policies, robots that can or cannot turn the
tool, and translation-only policies left as they were."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from deformernet.control.servo import (
    MAX_ROTATION,
    ServoConfig,
    ShapeServo,
)
from deformernet.geometry.rotation import rotation_matrix, rotation_vector
from deformernet.models.config import DeformerNetConfig
from deformernet.models.deformernet import DeformerNet
from deformernet.models.policy import (
    DeformerNetPolicy,
    DeformerNetPosePolicy,
    PoseStep,
    load_policy,
    load_pose_policy,
    make_policy,
)
from deformernet.models.rotation import MAX_STEP_ROTATION
from deformernet.robots.dvrk_ros import DvrkConfig, DvrkPsm, MotionRefused
from deformernet.robots.interface import RotationUnsupported, rotation_refusal
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.goals import build_goal
from deformernet.sim.objects import sample_object
from deformernet.sim.scene import SceneConfig, SimConfig
from deformernet.sim.world import SimWorld, WorldConfig
from tests.control._helpers import TINY_ENCODER, first_step_and_raw

GOAL_TURN = np.array([0.0, math.radians(45.0), 0.0])
"""The goal's tool turn: 45 degrees, more than one step's 30-degree clip."""


@pytest.fixture(scope="module")
def pose_goal():
    """A 200-vertex box in a full-pose world (6 held vertices) and a goal made by moving the
    grasped point and turning the tool by `GOAL_TURN`; the world is left at the start."""
    scene = SceneConfig(sim=SimConfig(grasp_min_vertices=6))
    world = SimWorld(WorldConfig(full_tool_pose=True, scene=scene))
    world.reset(sample_object("box", 5, True, np.random.default_rng(0), target_vertices=200))
    goal = build_goal(world, 0.03, np.random.default_rng(0), turn=lambda: GOAL_TURN)
    yield world, goal
    world.close()


class GoalPoseOracle:
    """Test oracle only: knows the tool pose that made the goal and steps towards it (the
    translation clipped to 3 cm; the loop clips the rotation), or only translates."""

    def __init__(self, robot: SimRobot, goal, rotate: bool = True) -> None:
        self.robot, self.goal, self.rotates = robot, goal, rotate

    def set_goal(self, goal: object) -> None:
        """The goal cloud is not looked at."""

    def predict(self, current: object):
        dx = np.clip(self.goal.tool_position - self.robot.tool_position(), -0.03, 0.03)
        if not self.rotates:
            return dx
        return PoseStep(dx, self.goal.tool_rotation @ self.robot.tool_rotation().T)


def raw_angle_deg(rotation: torch.Tensor) -> float:
    """The angle (degrees) of a model's unclipped rotation [1, 1, 3, 3]."""
    return math.degrees(float(np.linalg.norm(rotation_vector(rotation[0, 0].double().numpy()))))


class Untouchable:
    def __getattr__(self, name):
        raise AssertionError(f"used {name} before the rotation was refused")


def _tiny(tmp_path, name: str, turn_deg: float | None = None, **head) -> DeformerNet:
    """An untrained model on TINY_ENCODER saved under tmp_path/name; with `turn_deg` its
    rotation outputs start near that turn about z (whatever the head's initialisation)."""
    torch.manual_seed(0)
    model = DeformerNet(DeformerNetConfig(encoder=TINY_ENCODER, head=(16,), **head))
    if turn_deg is not None:
        with torch.no_grad():
            rot = torch.from_numpy(rotation_matrix(np.array([0, 0, math.radians(turn_deg)])))
            model.out.weight[3:] *= 0.01
            model.out.bias[3:] = torch.cat((rot[:, 0], rot[:, 1])).float()
    model.save_pretrained(tmp_path / name, {"labels": {"scale_from_metres": 1000.0}})
    return model


def test_the_scripted_pose_policy_gets_closer_than_without_its_rotation(pose_goal):
    world, goal = pose_goal
    robot, camera = SimRobot(world), SimCamera(world)
    cfg = ServoConfig(max_steps=5, success_chamfer_paper=0.1)
    world.set_state(goal.start_state)
    pose = ShapeServo(GoalPoseOracle(robot, goal), robot, camera, cfg).run(goal.cloud)
    angle_left = world.angle_error_deg(goal.tool_rotation)
    world.set_state(goal.start_state)
    shift = ShapeServo(GoalPoseOracle(robot, goal, False), robot, camera, cfg).run(goal.cloud)
    # measured: 15.1 -> 4.3 -> 1.4 mm (turns 30, 15 deg) against 15.1 -> 9.8 mm
    assert pose.success and pose.chamfer_mm[-1] < 0.3 * shift.chamfer_mm[-1], (
        pose.chamfer_mm,
        shift.chamfer_mm,
    )
    assert not shift.success and angle_left < 2.0
    assert len(pose.rotations) == pose.steps >= 2 and shift.rotations == []
    angles = [float(np.linalg.norm(r)) for r in pose.rotations]
    assert angles[0] == pytest.approx(MAX_ROTATION) and max(angles) <= MAX_ROTATION + 1e-12


def test_an_untrained_pose_deformernet_runs_through_the_loop_within_the_clip(pose_goal, tmp_path):
    world, goal = pose_goal
    model = _tiny(tmp_path, "pose", turn_deg=90.0, rotation=True)
    policy = load_policy(tmp_path / "pose")
    assert type(policy) is DeformerNetPosePolicy and policy.rotates
    assert type(make_policy("deformernet-pose", tmp_path / "pose")) is DeformerNetPosePolicy
    # one step as the model says: its translation in metres, its rotation capped at 30 degrees
    step, raw = first_step_and_raw(world, goal, policy, model)
    np.testing.assert_allclose(step.translation, raw.translation[0, 0].numpy() / 1000, atol=1e-6)
    assert raw_angle_deg(raw.rotation) > 80.0  # the clip is what bounds the step
    assert np.linalg.norm(rotation_vector(step.rotation)) == pytest.approx(MAX_STEP_ROTATION)
    np.testing.assert_allclose(step.rotation.T @ step.rotation, np.eye(3), atol=1e-9)

    robot = SimRobot(world)
    rec = ShapeServo(policy, robot, SimCamera(world), ServoConfig(max_steps=2)).run(goal.cloud)
    assert not rec.stop_reason.startswith("policy_error"), rec.stop_reason
    assert rec.steps >= 1 and len(rec.rotations) == rec.steps
    assert all(np.linalg.norm(r) <= MAX_ROTATION + 1e-12 for r in rec.rotations)
    assert MAX_ROTATION == MAX_STEP_ROTATION


def _check_rotation_refused(robot, error: type[Exception], match: str, servo_match: str) -> None:
    """`robot` refuses a tool rotation with `error` (matching `match`), and the servo loop refuses
    a pose policy on it before moving or observing anything (its line matching `servo_match`)."""
    with pytest.raises(error, match=match):
        robot.move_tool(np.zeros(3), 1.0, rotation=np.eye(3))
    servo = ShapeServo(GoalPoseOracle(robot, None), robot, Untouchable())
    with pytest.raises(ValueError, match=f"robot cannot: {servo_match}"):
        servo.run(np.random.default_rng(0).uniform(-0.05, 0.05, (500, 3)))


def test_a_world_without_full_tool_pose_refuses_a_rotation_before_moving():
    robot = SimRobot(SimWorld(WorldConfig()))  # never reset: any use of it would fail
    reason = rotation_refusal(robot)
    assert "full_tool_pose" in reason and "\n" not in reason
    _check_rotation_refused(
        robot, RotationUnsupported, "full_tool_pose", "SimRobot: .*full_tool_pose"
    )


def test_the_dvrk_driver_refuses_a_rotation_and_sends_nothing():
    arm = DvrkPsm.__new__(DvrkPsm)  # no connection: the refusal comes before any use of one
    arm.config = DvrkConfig()
    refused = "dvrk: refused a tool rotation"
    line = arm.rotation_refusal()
    assert line.startswith(refused) and "\n" not in line
    _check_rotation_refused(arm, MotionRefused, f"^{refused}", refused)


def test_a_robot_whose_move_takes_no_rotation_is_read_as_translation_only():
    class Shifter:
        def move_tool(self, delta, time_limit):
            raise AssertionError("moved")

    assert rotation_refusal(Shifter()) == (
        "Shifter: move_tool takes no rotation; this robot moves in translation only"
    )
    assert rotation_refusal(SimRobot(SimWorld(WorldConfig(full_tool_pose=True)))) is None


def test_a_translation_only_checkpoint_s_policy_is_unchanged(tmp_path):
    model = _tiny(tmp_path, "shift")
    policy = load_policy(tmp_path / "shift")
    assert type(policy) is DeformerNetPolicy and not hasattr(policy, "rotates")
    cloud = np.random.default_rng(0).uniform(-0.05, 0.05, (300, 3))
    dx = policy(cloud, cloud + [0.0, 0.0, 0.01])
    assert isinstance(dx, np.ndarray) and dx.shape == (3,)
    with torch.no_grad():
        cur, goal = policy._prepare(cloud, "c"), policy._prepare(cloud + [0.0, 0.0, 0.01], "g")
        np.testing.assert_allclose(dx, model(cur, goal)[0].double().numpy() / 1000, atol=1e-9)
    with pytest.raises(ValueError, match=r"shift: a pose policy needs a one-arm rotation head"):
        load_pose_policy(tmp_path / "shift")
    _tiny(tmp_path, "two", arms=2, rotation=True)
    with pytest.raises(ValueError, match="read it with DeformerNet.split_output"):
        load_policy(tmp_path / "two")


def test_a_translation_only_episode_records_no_rotations(pose_goal):
    """A plain displacement policy in the full-pose world: no rotation moves, none recorded."""
    world, goal = pose_goal
    world.set_state(goal.start_state)
    robot = SimRobot(world)
    r0 = robot.tool_rotation()
    calls = []

    def shift(current, goal_cloud):
        calls.append(1)
        return np.array([0.0, 0.0, 0.01]) if len(calls) == 1 else np.zeros(3)

    rec = ShapeServo(shift, robot, SimCamera(world)).run(goal.cloud)
    assert rec.steps == 1 and rec.rotations == [] and rec.stop_reason.startswith("no_progress")
    assert world.angle_error_deg(r0) < 5.0  # only the shaft's pivot turned it


def test_a_lost_pose_is_returned_to_with_its_rotation(pose_goal):
    """Servoing past the tolerance (`fine.aim`), a move that loses the shape is undone: the
    return moves turn the tool back to the best observation's rotation too."""
    from deformernet.control.fine import FinePhaseConfig

    world, goal = pose_goal
    world.set_state(goal.start_state)
    robot = SimRobot(world)
    oracle, moves = GoalPoseOracle(robot, goal), []

    class ThenAstray(GoalPoseOracle):
        def predict(self, current):
            moves.append(1)
            if len(moves) == 1:
                return oracle.predict(current)
            return PoseStep(np.array([0.0, 0.0, 0.02]), rotation_matrix(np.array([0.35, 0.0, 0.0])))

    cfg = ServoConfig(max_steps=4, fine=FinePhaseConfig(aim=0.5))
    rec = ShapeServo(ThenAstray(robot, goal), robot, SimCamera(world), cfg).run(goal.cloud)
    best = int(np.argmin(rec.chamfer_paper[:-1]))
    # measured: 0.168 (turned 30 deg), astray 0.279 (20 deg), back in two moves (19, 1 deg) 0.160
    assert rec.phases[2:] and set(rec.phases[2:]) == {"return"}, rec.phases
    assert len(rec.rotations) == rec.steps and np.linalg.norm(rec.rotations[2]) > 0.25
    assert rec.success and rec.chamfer_paper[-1] < 0.2, rec.chamfer_paper
    np.testing.assert_allclose(rec.tool_path[-1], rec.tool_path[best], atol=1.5e-3)
    # the best observation's tool was 15 degrees short of the goal's (45, clipped to 30)
    assert abs(world.angle_error_deg(goal.tool_rotation) - 15.0) < 2.0
