"""The servo loop with two arms: two-arm policies, robots that can or cannot move two tools,
and the clearance between the instruments."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from deformernet.control.servo import ServoConfig, ShapeServo
from deformernet.models.config import DeformerNetConfig
from deformernet.models.deformernet import DeformerNet
from deformernet.models.policy import (
    DeformerNetTwoArmPolicy,
    load_policy,
    load_two_arm_policy,
    make_policy,
)
from deformernet.robots.dvrk_ros import DvrkConfig, DvrkPsm
from deformernet.robots.files import RecordingRobot, TwoArmRecordingRobot, recording_robot
from deformernet.robots.interface import ToolsMove, arms_reversed, two_arm_refusal
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.goals import build_two_arm_goal
from deformernet.sim.objects import sample_object
from deformernet.sim.world import SimWorld, WorldConfig
from tests.control._helpers import TINY_ENCODER, first_step_and_raw

STEP = 0.03
"""The scripted policies' step clip (m): a goal takes several steps."""


@pytest.fixture(scope="module")
def two_arm_goal():
    """A 200-vertex box in a two-arm world and a goal made by moving both grasped points
    (`build_two_arm_goal`, offsets up to 5 cm); the world is left at the start."""
    world = SimWorld(WorldConfig(arms=2))
    world.reset(sample_object("box", 5, True, np.random.default_rng(1), target_vertices=200))
    goal = build_two_arm_goal(world, 0.05, np.random.default_rng(0))
    yield world, goal
    world.close()


class GoalToolsOracle:
    """Test oracle only: knows both tool positions that made the goal and steps each arm
    towards its own (clipped to `STEP` per axis); with `both` False, only arm 0's, as a
    one-arm policy (the other arm holds still)."""

    def __init__(self, robot: SimRobot, goal, both: bool = True) -> None:
        self.robot, self.goal = robot, goal
        self.arms = 2 if both else 1

    def set_goal(self, goal: object) -> None:
        """The goal cloud is not looked at."""

    def predict(self, current: object) -> np.ndarray:
        if self.arms == 1:
            return np.clip(self.goal.tool_position - self.robot.tool_position(), -STEP, STEP)
        return np.clip(self.goal.tool_positions - self.robot.tool_positions(), -STEP, STEP)


class Untouchable:
    def __getattr__(self, name):
        raise AssertionError(f"used {name} before the two-arm move was refused")


def test_the_scripted_two_arm_policy_gets_closer_than_moving_arm_0_alone(two_arm_goal):
    world, goal = two_arm_goal
    robot, camera = SimRobot(world), SimCamera(world)
    cfg = ServoConfig(max_steps=8)
    world.set_state(goal.start_state)
    both = ShapeServo(GoalToolsOracle(robot, goal), robot, camera, cfg).run(goal.cloud)
    world.set_state(goal.start_state)
    tip1 = world.tool_position(1)
    arm0 = ShapeServo(GoalToolsOracle(robot, goal, False), robot, camera, cfg).run(goal.cloud)
    # measured: 7.72 -> 2.57 mm in one step (chamfer_paper 0.089) against 7.72 -> 7.73 -> 7.59
    assert both.success and both.chamfer_mm[-1] < 0.5 * arm0.chamfer_mm[-1], (
        both.chamfer_mm,
        arm0.chamfer_mm,
    )
    assert not arm0.success
    assert both.arms == 2 and arm0.arms == 1
    assert all(a.shape == (2, 3) for a in both.actions) and len(both.tool_path) == both.steps + 1
    assert len(both.blocked) == both.steps and not any(both.blocked)
    assert arm0.blocked == [] and all(a.shape == (3,) for a in arm0.actions)
    # both tips covered most of the way to their goal positions (the loop stops on the chamfer,
    # not on the tips); moving arm 0 alone left arm 1 where it was
    start_gap = np.linalg.norm(both.tool_path[0] - goal.tool_positions, axis=1)
    end_gap = np.linalg.norm(both.tool_path[-1] - goal.tool_positions, axis=1)
    assert (end_gap < 0.2 * start_gap).all(), (start_gap, end_gap)
    np.testing.assert_allclose(world.tool_position(1), tip1, atol=2e-3)


def _tiny_two_arm(tmp_path, name: str = "two", **head) -> DeformerNet:
    """An untrained two-arm model on TINY_ENCODER saved under tmp_path/name, its outputs near
    20 cm up for both arms (far beyond the loop's clip), whatever the initialisation."""
    torch.manual_seed(0)
    model = DeformerNet(DeformerNetConfig(encoder=TINY_ENCODER, head=(16,), arms=2, **head))
    if not head:
        with torch.no_grad():
            model.out.weight *= 0.01
            model.out.bias[:] = torch.tensor([5.0, 0.0, 200.0, -5.0, 0.0, 200.0])
    model.save_pretrained(tmp_path / name, {"labels": {"scale_from_metres": 1000.0}})
    return model


def test_an_untrained_two_arm_deformernet_runs_through_the_loop_within_the_clip(
    two_arm_goal, tmp_path
):
    world, goal = two_arm_goal
    model = _tiny_two_arm(tmp_path)
    policy = load_policy(tmp_path / "two")
    assert type(policy) is DeformerNetTwoArmPolicy and policy.arms == 2
    assert type(make_policy("deformernet-two-arm", tmp_path / "two")) is DeformerNetTwoArmPolicy
    step, motion = first_step_and_raw(world, goal, policy, model)
    raw = motion.translation[0].double().numpy() / 1000
    assert step.shape == (2, 3)
    np.testing.assert_allclose(step, raw, atol=1e-6)
    assert step[:, 2].min() > 0.15  # the clip is what bounds the move

    robot = SimRobot(world)
    cfg = ServoConfig(max_steps=2, max_action=0.02)
    tips = robot.tool_positions()
    rec = ShapeServo(policy, robot, SimCamera(world), cfg).run(goal.cloud)
    assert not rec.stop_reason.startswith("policy_error"), rec.stop_reason
    assert rec.steps == 2 and rec.arms == 2 and len(rec.blocked) == 2
    assert all(a.shape == (2, 3) and np.abs(a).max() <= 0.02 + 1e-12 for a in rec.actions)
    np.testing.assert_allclose(rec.actions[0][:, 2], [0.02, 0.02])
    rise = robot.tool_positions()[:, 2] - tips[:, 2]
    assert (rise > 0.025).all() and (rise < 0.045).all(), rise


def test_two_arm_heads_load_only_as_two_arm_translation_policies(tmp_path):
    _tiny_two_arm(tmp_path, "pose2", rotation=True)
    with pytest.raises(ValueError, match="two-arm rotation head .* not servoed") as err:
        load_policy(tmp_path / "pose2")
    assert "\n" not in str(err.value)
    torch.manual_seed(0)
    DeformerNet(DeformerNetConfig(encoder=TINY_ENCODER, head=(16,))).save_pretrained(
        tmp_path / "one", {"labels": {"scale_from_metres": 1000.0}}
    )
    with pytest.raises(ValueError, match="one: a two-arm policy needs a two-arm translation"):
        load_two_arm_policy(tmp_path / "one")


class TwoArmStill:
    """A two-arm policy that is refused before it is asked for anything."""

    arms = 2

    def set_goal(self, goal: object) -> None:
        raise AssertionError("set_goal before the two-arm move was refused")

    def predict(self, current: object) -> np.ndarray:
        raise AssertionError("predicted before the two-arm move was refused")


def _goal_cloud() -> np.ndarray:
    return np.random.default_rng(0).uniform(-0.05, 0.05, (500, 3))


def test_a_two_arm_recording_logs_both_tools_of_every_move(two_arm_goal, tmp_path):
    """`recording_robot` wraps a two-arm robot so that the loop still moves both tools, and
    every move is logged with both tools before and after."""
    world, goal = two_arm_goal
    world.set_state(goal.start_state)
    robot = SimRobot(world)
    recorder = recording_robot(robot, tmp_path / "moves.json")
    assert isinstance(recorder, TwoArmRecordingRobot) and two_arm_refusal(recorder) is None
    cfg = ServoConfig(max_steps=2)
    policy = GoalToolsOracle(robot, goal)
    rec = ShapeServo(policy, recorder, SimCamera(world), cfg).run(goal.cloud)
    moves = json.loads((tmp_path / "moves.json").read_text())["moves"]
    assert len(moves) == len(rec.actions) >= 1
    first = moves[0]
    assert np.asarray(first["tools_before_m"]).shape == (2, 3)
    np.testing.assert_allclose(moves[-1]["tools_after_m"], robot.tool_positions(), atol=1e-9)
    assert all(len(m["reached"]) == 2 and len(m["tracking_error_m"]) == 2 for m in moves)


def test_robots_that_cannot_move_two_tools_are_refused_before_moving(two_arm_goal):
    world, _ = two_arm_goal
    one = SimRobot(SimWorld(WorldConfig()))  # never reset: any use of it would fail
    assert "WorldConfig.arms 2" in two_arm_refusal(one)
    assert two_arm_refusal(SimRobot(world)) is None
    with pytest.raises(ValueError, match="robot cannot: SimRobot: this world has one arm"):
        ShapeServo(TwoArmStill(), one, Untouchable()).run(_goal_cloud())

    arm = DvrkPsm.__new__(DvrkPsm)  # no connection: the refusal comes before any use of one
    arm.config = DvrkConfig()
    with pytest.raises(ValueError, match="robot cannot: dvrk: refused a two-arm move") as err:
        ShapeServo(TwoArmStill(), arm, Untouchable()).run(_goal_cloud())
    assert "\n" not in str(err.value)

    # a recording wrapper forwards unknown attributes; it is not read as the two-arm robot
    recording = RecordingRobot(SimRobot(world))
    assert two_arm_refusal(recording).startswith("RecordingRobot: no move_tools")
    with pytest.raises(ValueError, match="robot cannot: RecordingRobot: no move_tools"):
        ShapeServo(TwoArmStill(), recording, Untouchable()).run(_goal_cloud())
    assert type(recording_robot(one)) is RecordingRobot
    with pytest.raises(ValueError, match="TwoArmRecordingRobot: SimRobot: this world has one"):
        TwoArmRecordingRobot(one)

    class TwoArmTurns(TwoArmStill):
        rotates = True

    with pytest.raises(ValueError, match="two arms move in translation only"):
        ShapeServo(TwoArmTurns(), SimRobot(world), Untouchable()).run(_goal_cloud())


class BlockedRobot:
    """Two tools that never move: every move is blocked by the clearance."""

    def __init__(self) -> None:
        self.moves = 0

    def tool_position(self) -> np.ndarray:
        return np.zeros(3)

    def tool_positions(self) -> np.ndarray:
        return np.zeros((2, 3))

    def joint_positions(self) -> np.ndarray:
        return np.zeros(6)

    def move_tool(self, delta, time_limit):
        raise AssertionError("moved one arm")

    def move_tools(self, deltas, time_limit):
        self.moves += 1
        return ToolsMove((False, False), True, 0.009)


class Approaching:
    """A camera whose cloud comes closer to the goal at every look (a third less off each)."""

    def __init__(self, goal: np.ndarray) -> None:
        self.goal, self.looks = goal, 0

    def object_cloud(self) -> np.ndarray:
        self.looks += 1
        return self.goal + [0.0, 0.0, 0.06 * (2 / 3) ** (self.looks - 1)]


def test_a_blocked_move_is_recorded_and_counts_as_not_improving():
    goal = _goal_cloud()
    robot, camera = BlockedRobot(), Approaching(goal)

    def push(current, goal_cloud):
        return np.full((2, 3), 0.01)

    push.arms = 2
    rec = ShapeServo(push, robot, camera, ServoConfig(patience=2)).run(goal)
    assert all(np.diff(rec.chamfer_paper) < 0), rec.chamfer_paper  # it did get closer
    assert rec.stop_reason == "no_progress_chamfer" and rec.steps == 2 == robot.moves
    assert rec.blocked == [True, True] and rec.tool_path[-1].shape == (2, 3)


class BlockedThenFree(BlockedRobot):
    """Blocks the moves listed in `blocked` (0-based move numbers) and lets the others pass."""

    def __init__(self, blocked: set[int]) -> None:
        super().__init__()
        self.blocked = blocked

    def move_tools(self, deltas, time_limit):
        self.moves += 1
        return ToolsMove((False, False), self.moves - 1 in self.blocked, 0.02)


@pytest.mark.parametrize(
    ("shrink", "blocked", "scales"),
    [
        (0.5, {0, 1}, [1.0, 0.5, 0.25, 1.0]),  # halves while blocked, back to 1 once not
        (0.5, {1}, [1.0, 1.0, 0.5, 1.0]),
        (1.0, {0, 1}, [1.0, 1.0, 1.0, 1.0]),  # 1: the blocked move is repeated
    ],
)
def test_a_move_after_a_blocked_one_is_shrunk(shrink, blocked, scales):
    goal = _goal_cloud()
    robot, camera = BlockedThenFree(blocked), Approaching(goal)

    def push(current, goal_cloud):
        return np.full((2, 3), 0.02)

    push.arms = 2
    cfg = ServoConfig(patience=10, max_steps=4, blocked_shrink=shrink)
    rec = ShapeServo(push, robot, camera, cfg).run(goal)
    assert rec.steps == 4 and rec.blocked == [i in blocked for i in range(4)]
    np.testing.assert_allclose([a[0, 0] / 0.02 for a in rec.actions], scales)


def test_the_sim_robot_does_not_move_to_targets_the_clearance_forbids(two_arm_goal):
    world, goal = two_arm_goal
    world.set_state(goal.start_state)
    robot = SimRobot(world)
    tips = robot.tool_positions()
    moved = robot.move_tools(np.stack([tips[1] - tips[0], np.zeros(3)]), 1.0)  # tip onto tip
    assert moved.blocked and moved.reached == (False, False) and moved.min_gap > 0.01
    np.testing.assert_array_equal(robot.tool_positions(), tips)
    with pytest.raises(ValueError, match=r"one \(3,\) per arm"):
        robot.move_tools(np.zeros(3), 1.0)


class PlacedTools(BlockedRobot):
    """Two tools at fixed places that record what each arm was asked to move."""

    def __init__(self, places: np.ndarray) -> None:
        super().__init__()
        self.places, self.sent = np.asarray(places, dtype=float), []

    def tool_positions(self) -> np.ndarray:
        return self.places.copy()

    def move_tools(self, deltas, time_limit):
        self.sent.append(np.asarray(deltas).copy())
        return ToolsMove((True, True), False, 0.05)


class ByPlace:
    """A two-arm policy whose rows name the tools by place (as a two-arm DeformerNet's do):
    row 0 for the tool further along +y, row 1 for the other."""

    arms = 2
    orders_arms_by_position = True

    def __call__(self, current, goal):
        return np.array([[0.01, 0.0, 0.0], [0.0, 0.0, 0.02]])


@pytest.mark.parametrize("reversed_arms", [False, True])
def test_a_head_that_names_tools_by_place_moves_the_arm_at_that_place(reversed_arms):
    """Arm 0 at +y gets row 0; with arm 1 at +y instead, arm 1 gets row 0 and arm 0 row 1."""
    places = np.array([[0.0, 0.04, 0.05], [0.0, -0.04, 0.05]])
    robot = PlacedTools(places[::-1] if reversed_arms else places)
    assert bool(arms_reversed(robot.tool_positions())) is reversed_arms
    cfg = ServoConfig(max_steps=1)
    ShapeServo(ByPlace(), robot, Approaching(_goal_cloud()), cfg).run(_goal_cloud())
    expected = ByPlace()(None, None)
    np.testing.assert_allclose(robot.sent[0], expected[::-1] if reversed_arms else expected)


def test_two_arm_labels_name_the_tools_by_place(tmp_path_factory, monkeypatch):
    """A pair's labels follow `arms_reversed` at its current state: the first row is the
    displacement of the tool further along `ARM_ORDER_AXIS`, whichever arm held it; the
    opposite axis gives every label in the other order."""
    import deformernet.robots.interface as interface
    from deformernet.data.dataset import TrajectoryStore
    from tests.training._helpers import tiny_dataset

    world = WorldConfig(hold_time=0.2, settle_time=0.5, arms=2)
    store = TrajectoryStore(tiny_dataset(tmp_path_factory, "two_by_place", world=world))
    rows, dx = store.pair_table_arms(pairing="later")
    assert len(rows) > 0
    for (ci, row, goal, *_), label in zip(rows, dx, strict=True):
        chunk = store.chunks[int(ci)]
        tools = np.stack([chunk.tool_position, chunk.tool_position2], axis=1)  # (K, 2, 3)
        move = tools[goal] - tools[row]
        np.testing.assert_allclose(label, move[::-1] if arms_reversed(tools[row]) else move)
    monkeypatch.setattr(interface, "ARM_ORDER_AXIS", (0.0, -1.0, 0.0))
    _, other = store.pair_table_arms(pairing="later")
    np.testing.assert_allclose(other, dx[:, ::-1])


def test_a_one_arm_move_into_the_other_instrument_is_not_made(two_arm_goal):
    """In a two-arm world a one-arm policy moves arm 0 (arm 1 holds still): a move onto arm
    1's tool is not made (False, nothing moves) instead of raising, as a two-arm move is
    blocked."""
    world, goal = two_arm_goal
    world.set_state(goal.start_state)
    robot = SimRobot(world)
    before = robot.tool_positions()
    assert robot.move_tool(before[1] - before[0], 2.0) is False
    np.testing.assert_allclose(robot.tool_positions(), before, atol=1e-9)
