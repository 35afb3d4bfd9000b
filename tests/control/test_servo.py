import numpy as np
import pytest

from deformernet.control.servo import ServoConfig, ShapeServo
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.objects import ObjectParams
from deformernet.sim.world import SimWorld


@pytest.fixture(scope="module")
def setup():
    """One grasped box and a goal made by moving the grasped point, then the start restored."""
    world = SimWorld()
    world.reset(ObjectParams(target_vertices=200))
    world.grasp(world.sample_manipulation_point(np.random.default_rng(0)))
    start = world.get_state()
    world.move_tool(np.array([0.02, 0.05, 0.06]))
    goal_cloud = world.observe().cloud
    goal_tool = world.tool_position()
    yield world, start, goal_cloud, goal_tool
    world.close()


def test_oracle_policy_reaches_the_goal(setup):
    world, start, goal_cloud, goal_tool = setup
    world.set_state(start)
    robot, camera = SimRobot(world), SimCamera(world)

    def oracle(current, goal):
        return np.clip(goal_tool - robot.tool_position(), -0.03, 0.03)

    rec = ShapeServo(oracle, robot, camera, ServoConfig(max_steps=10)).run(goal_cloud)
    assert rec.stop_reason == "success", rec.stop_reason
    assert rec.chamfer_paper[-1] < 0.2 < rec.chamfer_paper[0]
    assert rec.chamfer_mm[-1] < rec.chamfer_mm[0]
    assert len(rec.clouds) == rec.steps + 1 == len(rec.tool_path)
    assert np.linalg.norm(rec.tool_path[-1] - goal_tool) < 0.01


def test_zero_policy_stops_for_no_progress(setup):
    world, start, goal_cloud, _ = setup
    world.set_state(start)
    rec = ShapeServo(lambda c, g: np.zeros(3), SimRobot(world), SimCamera(world)).run(goal_cloud)
    assert rec.stop_reason == "no_progress_small_action"
    assert rec.steps == 0 and not rec.success


def test_nan_policy_is_caught_and_reported(setup):
    world, start, goal_cloud, _ = setup
    world.set_state(start)
    rec = ShapeServo(lambda c, g: np.array([np.nan, 0, 0]), SimRobot(world), SimCamera(world)).run(
        goal_cloud
    )
    assert rec.stop_reason.startswith("policy_error") and "non-finite" in rec.stop_reason


def test_bad_goal_fails_clearly(setup):
    world, *_ = setup
    servo = ShapeServo(lambda c, g: np.zeros(3), SimRobot(world), SimCamera(world))
    with pytest.raises(ValueError, match=r"goal cloud: has 1 distinct points \(10 in all\)"):
        servo.run(np.zeros((10, 3)))


def test_a_goal_in_millimetres_or_of_one_repeated_point_is_refused_by_the_python_api():
    """The same object-cloud check as predict, servo and select-mp, before any move."""

    class Unused:
        def __getattr__(self, name):
            raise AssertionError("the robot or camera was used before the goal was checked")

    servo = ShapeServo(lambda c, g: np.zeros(3), Unused(), Unused(), ServoConfig())
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="goal cloud: spans .* millimetres"):
        servo.run(rng.uniform(0, 100, (500, 3)))  # a 10 cm object written in mm
    with pytest.raises(ValueError, match="goal cloud: has 1 distinct points"):
        servo.run(np.tile([[0.01, 0.02, 0.03]], (1024, 1)))
