"""The servo loop's fine phase (`control.fine`), on a fake robot/camera/policy (no simulation):
the Broyden Jacobian, the damped least-squares step, the chamfer stop rules, shrinking steps,
and the loop unchanged with the defaults."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from deformernet.config import from_dict, parse_command, to_dict
from deformernet.control import servo as servo_module
from deformernet.control.fine import BroydenJacobian, FinePhaseConfig, ShapeFeature, dls_step
from deformernet.control.servo import ServoConfig, ShapeServo


class FakeWorld:
    """Robot and camera at once: a 16 x 16 plate whose points follow the tool with a weight
    that falls off from the grasp, plus a quadratic sag (so the Jacobian varies); the tool
    makes `gain` of every commanded move (an imperfect controller)."""

    def __init__(self, gain: float = 0.95, sag: float = 2.0) -> None:
        g = np.linspace(0.0, 0.1, 16)
        x, y = np.meshgrid(g, g)
        self.base = np.stack([x.ravel(), y.ravel(), 0.01 * np.sin(20 * x.ravel())], 1)
        grasp = np.array([0.1, 0.1, 0.0])
        self.w = np.exp(-((self.base - grasp) ** 2).sum(1) / (2 * 0.05**2))[:, None]
        self.tool0, self.tool = grasp.copy(), grasp.copy()
        self.gain, self.sag = gain, sag
        self.moves: list[np.ndarray] = []

    def cloud_at(self, tool: np.ndarray) -> np.ndarray:
        u = tool - self.tool0
        return self.base + self.w * u + self.sag * self.w * (u @ u) * np.array([0.0, 0.0, 1.0])

    def tool_position(self) -> np.ndarray:
        return self.tool.copy()

    def joint_positions(self) -> np.ndarray:
        return np.zeros(7)

    def move_tool(self, delta: np.ndarray, time_limit: float) -> bool:
        self.moves.append(np.asarray(delta, dtype=np.float64).copy())
        self.tool = self.tool + self.gain * np.asarray(delta)
        return True

    def object_cloud(self) -> np.ndarray:
        return self.cloud_at(self.tool)


class NoisyPolicy:
    """A stand-in network: 0.8 x the (clipped) way to the goal's tool position, plus an error
    (seeded Gaussian of `err` m per axis, and a constant `bias`)."""

    def __init__(self, world, goal_tool, err=0.004, seed=0, bias=(0.0, 0.0, 0.0)) -> None:
        self.world, self.goal_tool, self.err = world, np.asarray(goal_tool), err
        self.bias = np.asarray(bias, dtype=np.float64)
        self.rng = np.random.default_rng(seed)

    def __call__(self, current, goal):
        step = np.clip(self.goal_tool - self.world.tool_position(), -0.03, 0.03) * 0.8
        return step + self.err * self.rng.standard_normal(3) + self.bias


def episode(goal_u, err=0.004, seed=0, bias=(0.0, 0.0, 0.0), **servo):
    world = FakeWorld()
    goal_tool = world.tool0 + np.asarray(goal_u)
    cfg = ServoConfig(cloud_points=256, **servo)
    policy = NoisyPolicy(world, goal_tool, err, seed, bias)
    return ShapeServo(policy, world, world, cfg).run(world.cloud_at(goal_tool)), world


# -- every fine option off: the coarse loop ------------------------------------------------

# the actions of a noisy episode that ends for want of progress (seed 2)
WANDERING = [
    [0.025891, -0.021227, 0.019869],
    [-0.020091, 0.01813, 0.028341],
    [0.016338, -0.005908, -0.001828],
    [0.001637, 0.00062, -0.006356],
    [0.002643, -0.017548, 0.00613],
    [0.002931, 0.009163, -0.00915],
    [0.002964, -0.012177, 0.01229],
    [0.001323, 0.009306, -0.00136],
    [-0.01167, 0.00676, 0.016136],
    [-0.009078, -0.023504, -0.031743],
    [0.02262, 0.01294, 0.018213],
]

# (goal tool offset, policy error, seed, ServoConfig) -> (stop reason, actions), recorded with
# the loop before the fine phase existed
SCRIPTED = [
    (
        ((0.02, 0.05, 0.06), 0.004, 0, {}),
        ("success", [[0.016503, 0.023472, 0.026562], [0.003877, 0.020019, 0.025446]]),
    ),
    (
        ((0.02, 0.05, 0.06), 0.004, 1, {"success_chamfer_paper": 0.02}),
        (
            "no_progress_small_action",
            [
                [0.017382, 0.027286, 0.025322],
                [-0.002423, 0.022884, 0.025785],
                [0.002483, 0.004195, 0.010617],
            ],
        ),
    ),
    (
        ((0.03, -0.02, 0.04), 0.01, 2, {"success_chamfer_paper": 0.01, "max_steps": 12}),
        ("no_progress_chamfer", WANDERING),
    ),
    (
        (
            (0.03, -0.02, 0.04),
            0.01,
            2,
            {"success_chamfer_paper": 0.01, "max_steps": 6, "patience": 50},
        ),
        ("step_limit", WANDERING[:6]),
    ),  # fmt: skip
    (
        ((0.01, 0.0, 0.0), 0.0, 3, {"success_chamfer_paper": 0.001}),
        ("no_progress_small_action", [[0.008, 0.0, 0.0]]),
    ),
]


@pytest.mark.parametrize("case, expected", SCRIPTED)
def test_with_every_fine_option_off_the_loop_is_the_coarse_one(case, expected):
    goal_u, err, seed, servo = case
    rec, _ = episode(goal_u, err, seed, fine=FinePhaseConfig(chamfer_stop=False), **servo)
    reason, actions = expected
    assert rec.stop_reason == reason
    assert rec.steps == len(actions)
    np.testing.assert_allclose(np.array(rec.actions), np.array(actions), atol=1e-6)
    assert rec.phases == ["coarse"] * rec.steps and rec.summary()["fine_steps"] == 0


def test_fine_options_that_are_off_change_nothing_even_with_another_switch():
    off = FinePhaseConfig(chamfer_stop=False)
    base, _ = episode((0.03, -0.02, 0.04), 0.01, 2, success_chamfer_paper=0.01, fine=off)
    other, _ = episode(
        (0.03, -0.02, 0.04),
        0.01,
        2,
        success_chamfer_paper=0.01,
        fine=FinePhaseConfig(
            switch=50.0, jacobian_anchors=8, patience=1, min_move=0.1, chamfer_stop=False
        ),
    )
    assert not FinePhaseConfig(switch=50.0, chamfer_stop=False).enabled
    assert FinePhaseConfig().enabled  # the chamfer stop is on by default
    assert other.stop_reason == base.stop_reason
    np.testing.assert_array_equal(np.array(other.actions), np.array(base.actions))


# -- the Broyden Jacobian and its step ---------------------------------------------------------


def test_broyden_recovers_a_linear_map_from_three_moves():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((12, 3))
    jac = BroydenJacobian(12)
    for _ in range(3):
        dx = rng.uniform(-0.01, 0.01, 3)
        assert jac.update(dx, A @ dx)
        np.testing.assert_allclose(jac.J @ dx, A @ dx, atol=1e-12)  # the secant just made
    np.testing.assert_allclose(jac.J, A, atol=1e-9)
    assert jac.updates == 3


def test_broyden_keeps_the_map_over_further_moves_and_restarts_on_a_repeated_direction():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((9, 3))
    jac = BroydenJacobian(9)
    moves = [rng.uniform(-0.01, 0.01, 3) for _ in range(6)]
    moves.insert(4, moves[3] * 0.5)  # no new direction: a plain update, memory restarted
    for dx in moves:
        jac.update(dx, A @ dx)
    np.testing.assert_allclose(jac.J, A, atol=1e-9)
    # a new map: the last three moves' secants are matched exactly
    B = rng.standard_normal((9, 3))
    last = [rng.uniform(-0.01, 0.01, 3) for _ in range(3)]
    for dx in last:
        jac.update(dx, B @ dx)
    for dx in last:
        np.testing.assert_allclose(jac.J @ dx, B @ dx, atol=1e-9)


def test_broyden_ignores_tiny_and_non_finite_moves():
    jac = BroydenJacobian(6)
    assert not jac.update(np.full(3, 1e-6), np.ones(6))
    assert not jac.update(np.array([0.01, 0.0, 0.0]), np.full(6, np.nan))
    assert jac.updates == 0 and not jac.J.any()


def test_the_damped_least_squares_step_inverts_the_map():
    rng = np.random.default_rng(2)
    J = rng.standard_normal((30, 3))
    u = np.array([0.004, -0.002, 0.001])
    np.testing.assert_allclose(dls_step(J, J @ u, 1e-9), u, atol=1e-10)
    damped = dls_step(J, J @ u, 0.5)
    assert np.linalg.norm(damped) < np.linalg.norm(u)
    assert not dls_step(np.zeros((30, 3)), np.ones(30), 0.1).any()


def test_the_shape_feature_is_zero_at_the_goal_and_sees_a_shift():
    goal = FakeWorld().base * np.array([1.0, 1.0, 0.0])  # a flat plate
    feature = ShapeFeature(goal, 16)
    assert feature.target.shape == (48,)
    np.testing.assert_allclose(feature.error(goal), 0.0, atol=1e-12)
    shift = np.array([0.0, 0.0, 0.002])  # normal to the plate: the neighbours stay the same
    np.testing.assert_allclose(feature.error(goal + shift), np.tile(-shift, 16), atol=1e-9)


def test_the_jacobian_step_corrects_a_biased_network_near_the_goal():
    # a constant 3 mm error normal to the plate: the network alone keeps missing a tight
    # tolerance (small moves allowed, so that only the direction of the moves differs)
    goal_u, bias = (0.03, 0.02, 0.04), (0.0, 0.0, 0.003)
    tight = {"success_chamfer_paper": 0.01, "max_steps": 15, "min_action": 0.0002}
    base, _ = episode(goal_u, 0.0, 0, bias, **tight)
    fine = FinePhaseConfig(switch=4.0, jacobian_weight=1.0, jacobian_max_step=0.02)
    rec, _ = episode(goal_u, 0.0, 0, bias, fine=fine, **tight)
    assert not base.success
    assert rec.success, (rec.stop_reason, rec.chamfer_paper)
    assert rec.fine_steps >= 1 and rec.phases[0] == "coarse"


# -- stop rules on scripted chamfer sequences --------------------------------------------------


class StillWorld:
    """A fixed cloud; the moves are only recorded."""

    def __init__(self) -> None:
        self.cloud = np.random.default_rng(0).uniform(0, 0.1, (128, 3))
        self.tool = np.zeros(3)
        self.moves: list[np.ndarray] = []

    def tool_position(self):
        return self.tool.copy()

    def joint_positions(self):
        return np.zeros(7)

    def move_tool(self, delta, time_limit):
        self.moves.append(np.asarray(delta).copy())
        self.tool = self.tool + delta
        return True

    def object_cloud(self):
        return self.cloud


def scripted(monkeypatch, chamfers, move=0.002, **servo):
    """Run the loop with chamfer_paper read from `chamfers` (one per observation) and a policy
    that always asks for `move` (m) on every axis (tolerance 0.1 unless given)."""
    values = iter(chamfers)
    monkeypatch.setattr(servo_module, "chamfer_paper", lambda goal, cloud: next(values))
    world = StillWorld()
    cfg = ServoConfig(cloud_points=128, **{"success_chamfer_paper": 0.1, **servo})
    rec = ShapeServo(lambda c, g: np.full(3, move), world, world, cfg).run(world.cloud)
    return rec, world


def test_the_coarse_rule_stops_on_a_small_predicted_move(monkeypatch):
    rec, _ = scripted(monkeypatch, [0.15], fine=FinePhaseConfig(chamfer_stop=False))
    assert rec.stop_reason == "no_progress_small_action" and rec.steps == 0


def test_chamfer_stop_makes_small_moves_while_the_chamfer_improves(monkeypatch):
    fine = FinePhaseConfig(chamfer_stop=True)
    rec, world = scripted(monkeypatch, [0.15, 0.14, 0.13, 0.12, 0.09], fine=fine)
    assert rec.stop_reason == "success" and rec.steps == 4
    assert rec.phases == ["fine"] * 4
    np.testing.assert_allclose(world.moves, 0.002)  # below min_action, made


def test_chamfer_stop_gives_up_after_its_patience_without_enough_improvement(monkeypatch):
    fine = FinePhaseConfig(chamfer_stop=True, patience=2, min_improvement=0.02)
    # 0.149 and 0.148 improve by less than 2 % of the best (0.15): two steps without progress
    rec, _ = scripted(monkeypatch, [0.15, 0.149, 0.148, 0.01], fine=fine)
    assert rec.stop_reason == "no_progress_chamfer" and rec.steps == 2
    fine = FinePhaseConfig(chamfer_stop=True, patience=3, min_improvement=0.0)
    rec, _ = scripted(monkeypatch, [0.15, 0.149, 0.149, 0.149, 0.149], fine=fine)
    assert rec.stop_reason == "no_progress_chamfer" and rec.steps == 4


def test_chamfer_stop_keeps_going_while_each_step_improves_enough(monkeypatch):
    fine = FinePhaseConfig(chamfer_stop=True, patience=1, min_improvement=0.05)
    chamfers = [0.19 * 0.94**i for i in range(10)]  # 6 % better each step, never below 0.1
    rec, _ = scripted(monkeypatch, chamfers, max_steps=6, fine=fine)
    assert rec.stop_reason == "step_limit" and rec.steps == 6


def test_chamfer_stop_still_stops_on_a_move_under_its_floor(monkeypatch):
    fine = FinePhaseConfig(chamfer_stop=True, min_move=0.0005)
    rec, _ = scripted(monkeypatch, [0.15], move=0.0003, fine=fine)
    assert rec.stop_reason == "no_progress_small_action" and rec.steps == 0


def test_above_the_switch_distance_the_coarse_rules_apply(monkeypatch):
    fine = FinePhaseConfig(chamfer_stop=True, switch=2.0)
    rec, _ = scripted(monkeypatch, [0.25], fine=fine)  # 0.25 >= 2 x 0.1
    assert rec.stop_reason == "no_progress_small_action" and rec.steps == 0
    # a large move first (coarse), then small moves once below the switch distance (fine)
    moves = iter([0.02, 0.002, 0.002])
    values = iter([0.3, 0.15, 0.12, 0.05])
    monkeypatch.setattr(servo_module, "chamfer_paper", lambda goal, cloud: next(values))
    world = StillWorld()
    cfg = ServoConfig(cloud_points=128, success_chamfer_paper=0.1, fine=fine)
    rec = ShapeServo(lambda c, g: np.full(3, next(moves)), world, world, cfg).run(world.cloud)
    assert rec.stop_reason == "success" and rec.phases == ["coarse", "fine", "fine"]


def test_return_to_best_goes_back_to_where_the_best_shape_was_seen(monkeypatch):
    fine = FinePhaseConfig(chamfer_stop=True, patience=2, return_to_best=True)
    rec, world = scripted(monkeypatch, [0.15, 0.12, 0.13, 0.14, 0.09], fine=fine)
    assert rec.stop_reason == "success" and rec.success and rec.steps == 4
    assert rec.phases == ["fine", "fine", "fine", "return"]
    np.testing.assert_allclose(world.moves[-1], -0.004)  # from 3 moves of 2 mm back to 1
    np.testing.assert_allclose(rec.tool_path[-1], rec.tool_path[1])
    # back, but not below the tolerance: the stop reason stays, the result is the last shape
    rec, _ = scripted(monkeypatch, [0.15, 0.12, 0.13, 0.14, 0.125], fine=fine)
    assert rec.stop_reason == "no_progress_chamfer" and not rec.success
    assert rec.chamfer_paper[-1] == 0.125 and rec.phases[-1] == "return"


def test_return_to_best_stays_when_the_best_is_the_last_or_above_the_switch(monkeypatch):
    fine = FinePhaseConfig(return_to_best=True, chamfer_stop=False)
    rec, _ = scripted(monkeypatch, [0.15], fine=fine)  # small move: stops at its best
    assert rec.stop_reason == "no_progress_small_action" and rec.steps == 0
    chamfers = [0.5, 0.4, 0.45, 0.46, 0.47]  # best 0.4: above 2 x 0.1, a coarse shape
    rec, _ = scripted(monkeypatch, chamfers, move=0.01, fine=fine)
    assert rec.stop_reason == "no_progress_chamfer" and "return" not in rec.phases


def test_aim_keeps_servoing_past_the_tolerance_until_aim_times_it(monkeypatch):
    fine = FinePhaseConfig(chamfer_stop=True, aim=0.6)
    rec, _ = scripted(monkeypatch, [0.15, 0.09, 0.07, 0.05], fine=fine)
    assert rec.stop_reason == "success" and rec.success and rec.steps == 3
    assert rec.chamfer_paper[-1] == 0.05  # 0.09 and 0.07 are under 0.1 but not under 0.06


def test_aim_ends_back_at_the_best_shape_when_later_moves_lost_the_tolerance(monkeypatch):
    fine = FinePhaseConfig(chamfer_stop=True, patience=2, aim=0.5)
    # under 0.1 at 0.08, then a move makes it worse (0.11): past the tolerance one move without
    # progress ends the loop (patience 1 there), and the tool goes back to 0.08's position
    rec, world = scripted(monkeypatch, [0.15, 0.08, 0.11, 0.085], fine=fine)
    assert rec.phases == ["fine", "fine", "return"]
    np.testing.assert_allclose(rec.tool_path[-1], rec.tool_path[1])
    assert rec.success and rec.stop_reason == "success" and rec.chamfer_paper[-1] == 0.085
    # the return itself can miss: the result is the last observation, and it is a miss
    rec, _ = scripted(monkeypatch, [0.15, 0.08, 0.11, 0.105], fine=fine)
    assert not rec.success and rec.stop_reason == "no_progress_chamfer"


def test_the_return_re_aims_until_the_tool_is_back_where_the_best_shape_was(monkeypatch):
    """An arm that makes only 60 % of each move: one return move would land 40 % short."""
    values = iter([0.15, 0.08, 0.11, 0.085])
    monkeypatch.setattr(servo_module, "chamfer_paper", lambda goal, cloud: next(values))
    world = StillWorld()
    plain = world.move_tool

    def short(delta, time_limit):
        return plain(0.6 * np.asarray(delta), time_limit)

    world.move_tool = short
    fine = FinePhaseConfig(chamfer_stop=True, patience=2, aim=0.5, min_move=0.0005)
    cfg = ServoConfig(cloud_points=128, success_chamfer_paper=0.1, fine=fine)
    rec = ShapeServo(lambda c, g: np.full(3, 0.01), world, world, cfg).run(world.cloud)
    returns = rec.phases.count("return")
    assert 2 <= returns <= servo_module.RETURN_MOVES
    assert np.abs(rec.tool_path[-1] - rec.tool_path[1]).max() <= 0.0005
    assert rec.success


def test_aim_stops_without_a_return_when_the_last_shape_is_under_the_tolerance(monkeypatch):
    fine = FinePhaseConfig(chamfer_stop=True, patience=2, aim=0.5)
    rec, _ = scripted(monkeypatch, [0.15, 0.08, 0.079], fine=fine)
    assert rec.success and "return" not in rec.phases and rec.chamfer_paper[-1] == 0.079
    assert rec.steps == 2  # 0.079 is not 2 % better than 0.08: past the tolerance, the end


def test_aim_of_one_is_the_loop_that_stops_at_the_tolerance(monkeypatch):
    rec, _ = scripted(monkeypatch, [0.15, 0.09, 0.01], fine=FinePhaseConfig(chamfer_stop=True))
    assert rec.stop_reason == "success" and rec.steps == 1 and rec.chamfer_paper[-1] == 0.09


# -- shrinking steps -----------------------------------------------------------------------


def test_step_scale_follows_the_error_within_its_bounds():
    fine = FinePhaseConfig(step_shrink=True, switch=2.0, step_scale_min=0.3)
    assert fine.step_scale(0.2, 0.1) == pytest.approx(1.0)
    assert fine.step_scale(0.15, 0.1) == pytest.approx(0.75)
    assert fine.step_scale(0.11, 0.1) == pytest.approx(0.55)
    assert FinePhaseConfig(step_shrink=True, step_scale_min=0.6).step_scale(0.11, 0.1) == 0.6
    assert FinePhaseConfig().step_scale(0.11, 0.1) == 1.0  # off


def test_shrinking_steps_scale_the_moves_made_in_the_fine_phase(monkeypatch):
    fine = FinePhaseConfig(step_shrink=True, switch=2.0)
    rec, world = scripted(monkeypatch, [0.5, 0.15, 0.11, 0.09], move=0.01, fine=fine)
    assert rec.stop_reason == "success"
    np.testing.assert_allclose([m[0] for m in world.moves], [0.01, 0.0075, 0.0055])
    np.testing.assert_allclose(np.array(rec.actions), np.array(world.moves))
    # the small-move rule reads the move before shrinking: a 6 mm move shrunk to 3.3 mm is made
    rec, world = scripted(monkeypatch, [0.11, 0.09], move=0.006, fine=fine)
    assert rec.stop_reason == "success" and world.moves[0][0] == pytest.approx(0.0033)


# -- options -------------------------------------------------------------------------------


def test_the_fine_options_parse_round_trip_and_are_checked():
    from deformernet.evaluation.generalization import GeneralizationConfig

    argv = [
        "--servo.success-chamfer-paper",
        "0.1",
        "--servo.fine.jacobian-weight",
        "0.5",
        "--servo.fine.step-shrink",
        "--servo.fine.chamfer-stop",
        "--servo.fine.switch",
        "3",
    ]
    cfg = parse_command(GeneralizationConfig, argv, "evaluate generalization")
    fine = cfg.servo.fine
    assert (fine.jacobian_weight, fine.step_shrink, fine.chamfer_stop) == (0.5, True, True)
    assert fine.switch == 3.0 and fine.enabled
    again = from_dict(ServoConfig, to_dict(cfg.servo))
    assert again == cfg.servo
    assert from_dict(ServoConfig, {"min_action": 0.005}).fine == FinePhaseConfig()  # old files
    with pytest.raises(ValueError, match=r"^--servo.fine.jacobian-weight: must be in \[0, 1\]"):
        parse_command(GeneralizationConfig, ["--servo.fine.jacobian-weight", "2"], "x")
    with pytest.raises(ValueError, match=r"^--servo.fine.switch: must be in \[1, 100\]"):
        parse_command(GeneralizationConfig, ["--servo.fine.switch", "0.5"], "x")
    assert dataclasses.fields(FinePhaseConfig)  # every numeric one has a range: test_config
