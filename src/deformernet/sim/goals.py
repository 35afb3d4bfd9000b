"""Goal shapes as the paper makes them, in one place for every consumer.

A goal is the object deformed by moving the grasped (manipulation) point by a random offset
(`sample_target_offset`: sideways, away from the fixed side, upwards) and letting it settle; its
camera view is the goal cloud, and the grasped, un-deformed start is restored afterwards. The
environments, every evaluation and the baselines build their goals with `build_goal`, so that
goals made from the same seed are the same everywhere (random numbers are drawn in one order:
the manipulation point, then the offset). `build_two_arm_goal` makes goals the same way in a
two-arm world (`WorldConfig.arms` 2): two points grasped, both tools moved together.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from deformernet.geometry.rotation import rotation_matrix
from deformernet.sim.arms import GRASP_SEPARATION, path_gap
from deformernet.sim.objects import sample_target_offset
from deformernet.sim.world import Observation, SimWorld


@dataclass
class Goal:
    """One goal; the world it was made in is back at `start_state`."""

    manipulation_point: np.ndarray
    """The grasped point whose move made the goal (the oracle manipulation point)."""
    offset: np.ndarray
    """The tool displacement that made the goal (m)."""
    start_state: dict
    """Grasped at `manipulation_point`, un-deformed: where servoing starts."""
    state: dict
    """The settled goal configuration (to observe it again, e.g. through a noisy camera)."""
    observation: Observation
    """The camera's view of the goal."""
    view: Any = None
    """What the caller's `view` returned at the goal (None without one)."""
    turn: np.ndarray | None = None
    """With a turn: the axis-angle vector (rad) by which the tool was also turned."""
    tool_rotation: np.ndarray | None = None
    """With a turn: the tool's rotation (3x3, world) at the goal."""

    @property
    def cloud(self) -> np.ndarray:
        """The goal cloud (FPS'd to the world's `cloud_points`)."""
        return self.observation.cloud

    @property
    def tool_position(self) -> np.ndarray:
        """Where the tool tip ended at the goal (m)."""
        return self.observation.tool_position

    @property
    def organized(self) -> np.ndarray:
        """H x W x 3 organized cloud of the goal view."""
        return self.observation.organized


def build_goal(
    world: SimWorld,
    offset_range: np.ndarray | float,
    rng: np.random.Generator,
    *,
    start_state: dict | None = None,
    view: Callable[[], Any] | None = None,
    turn: Callable[[], np.ndarray] | None = None,
) -> Goal:
    """Make a goal in `world`: grasp, move the tool by a sampled offset, observe, restore.

    Without `start_state` the manipulation point is drawn from `rng`
    (`SimWorld.sample_manipulation_point`) and grasped from the world's current state; with it,
    that grasped state is restored and its grasp point kept. The offset is then drawn from `rng`
    (`sample_target_offset(offset_range, rng)`). `view`, if given, is called at the goal before
    the world's own observation (a segmenting camera, say) and its result kept in `Goal.view`.
    `turn`, if given (a world with `full_tool_pose`), is called after the offset is drawn and
    returns an axis-angle vector (rad): the tool is also turned by it about its tip, and the
    goal records the turn and the tool's rotation. Without it nothing else is drawn or changed.
    """
    if start_state is None:
        point = world.sample_manipulation_point(rng)
        world.grasp(point)
        start_state = world.get_state()
    else:
        world.set_state(start_state)
        if world.grasp_point is None:
            raise ValueError("start_state: nothing is grasped in it; a goal moves a grasped point")
        point = world.grasp_point.copy()
    offset = sample_target_offset(offset_range, rng)
    turn_vector = rotation = None
    if turn is None:
        world.move_tool(offset)
    else:
        turn_vector, target = _draw_turn(world, turn, 0)
        world.move_tool_pose(world.tool_position() + offset, target)
        rotation = world.tool_rotation()
    state, seen, observation = _observe_and_restore(world, start_state, view)
    return Goal(point, offset, start_state, state, observation, seen, turn_vector, rotation)


def _draw_turn(
    world: SimWorld, turn: Callable[[], np.ndarray], arm: int
) -> tuple[np.ndarray, np.ndarray]:
    """(the axis-angle vector `turn` returns, rad; `arm`'s tool rotation turned by it)."""
    vector = np.asarray(turn(), dtype=np.float64).reshape(3)
    return vector, rotation_matrix(vector) @ world.tool_rotation(arm)


def _observe_and_restore(
    world: SimWorld, start_state: dict, view: Callable[[], Any] | None
) -> tuple[dict, Any, Observation]:
    """At the goal: (its state, what `view` returns, the world's observation); then the world
    is put back at `start_state`."""
    state = world.get_state()
    seen = None if view is None else view()
    observation = world.observe()
    world.set_state(start_state)
    return state, seen, observation


@dataclass(kw_only=True)
class TwoArmGoal(Goal):
    """A goal made by moving two grasped points together (`build_two_arm_goal`). The inherited
    fields are arm 0's (`manipulation_point`, `offset`, `turn`, `tool_rotation`, and
    `tool_position` from the observation); the `2` fields are arm 1's, as in `SimWorld`."""

    manipulation_point2: np.ndarray
    """Arm 1's grasped point (the oracle manipulation point of the second arm)."""
    offset2: np.ndarray
    """Arm 1's tool displacement that made the goal (m)."""
    tool_position2: np.ndarray
    """Where arm 1's tool tip ended at the goal (m)."""
    turn2: np.ndarray | None = None
    """With arm 1 turned: its axis-angle vector (rad)."""
    tool_rotation2: np.ndarray | None = None
    """With arm 1 turned: its tool's rotation (3x3, world) at the goal."""
    min_gap: float = float("nan")
    """Smallest gap (m) between the two instruments during the goal's move
    (`ArmsMoveResult.min_gap`)."""

    @property
    def manipulation_points(self) -> np.ndarray:
        """Both grasped points, 2 x 3 (arm 0's, arm 1's)."""
        return np.stack([self.manipulation_point, self.manipulation_point2])

    @property
    def offsets(self) -> np.ndarray:
        """Both tool displacements, 2 x 3 (m)."""
        return np.stack([self.offset, self.offset2])

    @property
    def tool_positions(self) -> np.ndarray:
        """Both tool tips at the goal, 2 x 3 (m)."""
        return np.stack([self.tool_position, self.tool_position2])

    @property
    def separation(self) -> float:
        """Distance (m) between the two manipulation points."""
        return float(np.linalg.norm(self.manipulation_point - self.manipulation_point2))


def _require_two_arms(world: SimWorld) -> None:
    if world.config.arms != 2:
        raise ValueError(
            "two-arm goal: this world has one arm; set WorldConfig.arms 2 (--world.arms)"
        )


def _grasps(world: SimWorld, point: np.ndarray, arm: int) -> bool:
    """Whether `world.grasp(point, arm=arm)` is accepted (the arm then holds there) or is one
    of the world's own refusals: out of the arm's reach, a vertex the other arm holds, the
    instruments closer than `arm_clearance` (the arm may then hold nothing)."""
    try:
        world.grasp(point, arm=arm)
    except ValueError:
        return False
    return True


def grasp_two_points(
    world: SimWorld,
    rng: np.random.Generator,
    min_separation: float = GRASP_SEPARATION,
    max_first_draws: int = 20,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw and grasp two manipulation points in a two-arm world; returns (arm 0's, arm 1's).

    The first point is `sample_manipulation_point(rng)`, as a one-arm goal draws it; the
    second is drawn from the rest of `graspable_vertices()` at least `min_separation` (m) from
    it, in an order drawn from `rng` (one permutation). The first candidate that the world lets
    arm 1 grasp with arm 0 at the first point is kept; when there is none (arm 0's instrument
    would cross arm 1's, say, with the first point nearer arm 1's side), the candidates are
    tried again with the arms swapped: the second point to arm 0, the first to arm 1. A first
    point that no candidate pairs with either way (one the other instrument cannot reach round,
    on a large or oddly placed object) is drawn again, from the world as it was, up to
    `max_first_draws` times; a first draw that pairs consumes `rng` exactly as before.
    """
    _require_two_arms(world)
    if not (np.isfinite(min_separation) and min_separation >= 0):
        raise ValueError(f"min_separation: metres >= 0, got {min_separation!r}")
    if isinstance(max_first_draws, bool) or not (
        isinstance(max_first_draws, int) and max_first_draws >= 1
    ):
        raise ValueError(f"max_first_draws: an integer >= 1, got {max_first_draws!r}")
    before = world.get_state()
    verts = world.vertex_positions()
    candidates = world.graspable_vertices()
    for draw in range(max_first_draws):
        if draw:
            world.set_state(before)
        first = world.sample_manipulation_point(rng)
        far = candidates[np.linalg.norm(verts[candidates] - first, axis=1) >= min_separation]
        order = [verts[i].copy() for i in rng.permutation(far)]
        world.grasp(first)
        for second in order:
            if _grasps(world, second, 1):
                return first, second
        for second in order:
            if _grasps(world, second, 0) and _grasps(world, first, 1):
                return second, first
    world.set_state(before)
    raise RuntimeError(
        f"two-arm goal: in {max_first_draws} draws of the first point, none had a graspable "
        f"point {min_separation * 1000:.0f} mm from it that the other arm reaches with the "
        f"instruments {world.config.arm_clearance * 1000:g} mm clear; lower min_separation"
    )


def build_two_arm_goal(
    world: SimWorld,
    offset_range: np.ndarray | float,
    rng: np.random.Generator,
    *,
    min_separation: float = GRASP_SEPARATION,
    start_state: dict | None = None,
    view: Callable[[], Any] | None = None,
    turns: Sequence[Callable[[], np.ndarray] | None] | None = None,
    max_draws: int = 100,
) -> TwoArmGoal:
    """`build_goal` for a two-arm world: grasp two points, move both tools together by their
    own sampled offsets (`move_tools_to`), observe, restore.

    Without `start_state` the points are drawn and grasped by `grasp_two_points` (at least
    `min_separation` apart); with it, that state (both arms grasping) is restored and its grasp
    points kept. Then, per arm in turn, the offset is drawn (`sample_target_offset`, one arm's
    distribution) and, with `turns[arm]` (a world with `full_tool_pose`), that arm's turn;
    a draw whose straight moves would bring the instruments closer than `arm_clearance`
    (`sim.arms.path_gap`, whichever arm arrives first) is redrawn, up to `max_draws` times.
    `view` is as in `build_goal`.
    """
    _require_two_arms(world)
    if turns is not None and len(turns) != 2:
        raise ValueError(f"turns: one per arm (a callable or None), got {len(turns)}")
    if start_state is None:
        points = grasp_two_points(world, rng, min_separation)
        start_state = world.get_state()
    else:
        world.set_state(start_state)
        if world.grasp_point is None or world.grasp_point2 is None:
            raise ValueError("start_state: a two-arm goal moves two grasped points; grasp both")
        points = (world.grasp_point.copy(), world.grasp_point2.copy())
    turns = turns or (None, None)
    starts = [world.tool_position(0), world.tool_position(1)]
    (rcm0, _), (rcm1, _) = world.instrument_segments()
    cfg = world.config
    for _ in range(max_draws):
        offsets, vectors, rotations = [], [None, None], [None, None]
        for arm in (0, 1):
            offsets.append(sample_target_offset(offset_range, rng))
            if turns[arm] is not None:
                vectors[arm], rotations[arm] = _draw_turn(world, turns[arm], arm)
        targets = [starts[a] + offsets[a] for a in (0, 1)]
        if path_gap((rcm0, rcm1), starts, targets, cfg.jaw_radius) >= cfg.arm_clearance:
            break
    else:
        raise RuntimeError(
            f"two-arm goal: no offsets in {max_draws} draws keep the instruments "
            f"{cfg.arm_clearance * 1000:g} mm apart; lower the offset range or the clearance"
        )
    turned = any(r is not None for r in rotations)
    result = world.move_tools_to(targets, rotations if turned else None)
    reached = [None if v is None else world.tool_rotation(a) for a, v in enumerate(vectors)]
    tip2 = world.tool_position(1)
    state, seen, observation = _observe_and_restore(world, start_state, view)
    return TwoArmGoal(
        manipulation_point=points[0],
        offset=offsets[0],
        start_state=start_state,
        state=state,
        observation=observation,
        view=seen,
        turn=vectors[0],
        tool_rotation=reached[0],
        manipulation_point2=points[1],
        offset2=offsets[1],
        tool_position2=tip2,
        turn2=vectors[1],
        tool_rotation2=reached[1],
        min_gap=result.min_gap,
    )
