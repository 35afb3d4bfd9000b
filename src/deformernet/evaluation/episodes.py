"""Test episodes as the paper builds them: an object, a manipulation point and a goal shape made
by moving the grasped point to a random target (`deformernet.sim.goals.build_goal`, exactly as
in training), then the start restored.

Shared by every evaluation command so that methods compare on identical goals. With an
`mp_selector` the grasp is chosen from the initial and goal clouds instead (see
`deformernet.control.manipulation_point`) and the episode starts grasped at that point.

Two arms (`two_arm_episode`, `two_arm_goal_episodes`, `servo_two_arm_with_regrasps`): a
two-arm goal (`sim.goals.build_two_arm_goal`), both grasp points chosen as a pair from the
clouds by a pair selector (`control.pair_selection`), and the one-arm re-grasp rule applied to
pairs. Either kind of goal may also turn the tools (`turn_max_deg`, `sample_turn` as in data).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from deformernet.control.config import (
    DEFAULT_PAIR_METHOD,
    DEFAULT_PAIR_ORDER,
    REGRASP_RADIUS_MM,
    Regrasp,
)
from deformernet.data.trajectories import sample_turn
from deformernet.sim.arms import instrument_gap
from deformernet.sim.goals import TwoArmGoal, build_goal, build_two_arm_goal
from deformernet.sim.objects import ObjectOptions, ObjectSpec, target_offset_range
from deformernet.sim.world import Observation, SimWorld

if TYPE_CHECKING:  # the selectors pull in torch; plain goal episodes do not need it
    from deformernet.control.manipulation_point import MPInputs, MPSelection, Selector
    from deformernet.control.pair_selection import PairInputs, PairSelection, PairSelector


@dataclass
class GoalEpisode:
    """One prepared episode; the world is left grasped at the start state when yielded."""

    object_index: int
    goal_index: int
    params: ObjectSpec
    manipulation_point: np.ndarray
    goal_cloud: np.ndarray
    goal_tool_position: np.ndarray
    start_state: dict
    """Grasped at `grasp_point`, un-deformed: where servoing starts."""
    rest_state: dict | None = None
    """The settled object before any grasp (re-grasp another point from here)."""
    initial: Observation | None = None
    """The camera's view of the rest state (what a selector sees besides the goal)."""
    goal_organized: np.ndarray | None = None
    """H x W x 3 organized cloud of the goal view."""
    candidates: np.ndarray | None = None
    """Graspable surface points at rest (free, upward-facing): the snapping targets."""
    grasp_point: np.ndarray | None = None
    """The point actually grasped in `start_state` (the oracle's unless a selector chose)."""
    mp_method: str = "oracle"
    selection: MPSelection | None = None
    """What the selector chose and why (None: the oracle point)."""
    goal_state: dict | None = None
    """The goal's settled state (simulation only: diagnostics observe it again)."""
    oracle_start_state: dict | None = None
    """Grasped at the point that made the goal (the oracle's start; evaluations that report
    the oracle beside the chosen grasp servo from it too)."""
    goal_turn: np.ndarray | None = None
    """With a turned goal: the tool's turn that made it (axis-angle, rad)."""
    goal_tool_rotation: np.ndarray | None = None
    """With a turned goal: the tool's rotation (3x3, world) at the goal."""

    @property
    def mp_error_mm(self) -> float:
        """Distance from the grasped point to the one that generated the goal (mm)."""
        grasp = self.manipulation_point if self.grasp_point is None else self.grasp_point
        return float(np.linalg.norm(grasp - self.manipulation_point) * 1e3)

    def mp_inputs(self) -> MPInputs:
        """The selector's inputs: clouds and organized images only, plus the candidates."""
        from deformernet.control.manipulation_point import MPInputs

        if self.initial is None or self.candidates is None:
            raise RuntimeError("episode: made without its initial view and candidates")
        return MPInputs(
            initial_cloud=self.initial.cloud,
            goal_cloud=self.goal_cloud,
            candidates=self.candidates,
            initial_organized=self.initial.organized,
            goal_organized=self.goal_organized,
        )


def graspable_points(world: SimWorld) -> np.ndarray:
    """Positions of the world's graspable vertices (free, upward-facing surface)."""
    return world.vertex_positions()[world.graspable_vertices()]


def grasp_from_rest(
    world: SimWorld, ep: GoalEpisode, point: np.ndarray, keep: np.ndarray | None = None
) -> tuple[np.ndarray, dict]:
    """`grasp_nearest` from the episode's rest state and candidates (those where the mask
    `keep` is True, when given)."""
    if ep.rest_state is None or ep.candidates is None:
        raise RuntimeError("episode: made without its rest state and candidates")
    cand = ep.candidates if keep is None else ep.candidates[keep]
    return grasp_nearest(world, ep.rest_state, cand, point)


class NoReachableCandidate(RuntimeError):
    """Neither the chosen point nor any candidate lies inside the PSM workspace."""


def grasp_nearest(
    world: SimWorld, rest_state: dict, candidates: np.ndarray, point: np.ndarray
) -> tuple[np.ndarray, dict]:
    """Restore `rest_state` and grasp `point`, or else the nearest of the candidates that the PSM
    reaches (a snapped point can lie outside its workspace, and so can its neighbours on a
    large object); returns (point, start state). Raises NoReachableCandidate when none is."""
    p = _grasp_first_reachable(world, candidates, point, before=lambda: world.set_state(rest_state))
    return p, world.get_state()


def _grasp_first_reachable(
    world: SimWorld,
    candidates: np.ndarray,
    point: np.ndarray,
    arm: int = 0,
    before: Callable[[], None] | None = None,
    itself: bool = True,
) -> np.ndarray:
    """Grasp with `arm` the point (unless `itself` is False), or else the nearest candidate the
    world accepts (`before()` runs ahead of each try); the point grasped. NoReachableCandidate
    when none is."""
    order = np.argsort(((candidates - np.asarray(point)) ** 2).sum(axis=1), kind="stable")
    last = "no candidates"
    first = [np.asarray(point, dtype=np.float64)] if itself else []
    for p in [*first, *candidates[order]]:
        if before is not None:
            before()
        try:
            if arm == 0:  # as a one-arm world (or a stand-in for one) takes it
                world.grasp(p)
            else:
                world.grasp(p, arm=arm)
        except ValueError as exc:
            last = str(exc)
            continue
        return np.asarray(p, dtype=np.float64).copy()
    raise NoReachableCandidate(f"no candidate near the selected point can be grasped ({last})")


def regrasp_elsewhere(
    world: SimWorld, ep: GoalEpisode, selector: Selector, tried: list[np.ndarray], radius: float
) -> bool:
    """After a miss: release (restore the rest state) and grasp the selector's best point at
    least `radius` (m) from every point in `tried`; False when the selector has none left.

    Uses the clouds only, as the first choice did, so it is no oracle: on a real arm it is
    "let go, wait for the tissue to settle, grasp the next-best point". `ep` then holds the
    new grasp (`grasp_point`, `start_state`, `selection`).
    """
    from deformernet.control.manipulation_point import NoPointLeft

    if not getattr(selector, "ranks", False):
        raise ValueError(f"mp_method {selector.method}: gives one point, it cannot re-grasp")
    inputs = replace(
        ep.mp_inputs(), exclude=np.asarray(tried, dtype=np.float64), exclude_radius=radius
    )
    try:
        ep.selection = selector.select(inputs)
    except NoPointLeft:
        return False
    # When the PSM cannot reach the chosen point, the fallback to a nearby candidate keeps
    # away from the tried points too, so a re-grasp never lands where one was tried.
    far = inputs.far_from_tried(inputs.candidates)
    try:
        ep.grasp_point, ep.start_state = grasp_from_rest(world, ep, ep.selection.point, far)
    except NoReachableCandidate:  # nothing reachable away from the tried points: no re-grasp
        return False
    return True


class Attempts(NamedTuple):
    """What `servo_with_regrasps` did for one goal."""

    records: list[Any]
    """every servo run's record, in order (the last one is the episode's result)"""
    tried: list[np.ndarray]
    """the point grasped for each record"""
    below: bool
    """the goal started below the loop's tolerance (nothing to do)"""
    returned_to_best: bool
    """the last record is a re-run from the best earlier grasp"""


def servo_with_regrasps(
    world: SimWorld,
    run: Callable[[], Any],
    ep: GoalEpisode,
    selector: Selector | None,
    regrasp: Regrasp,
    loop_tol: float,
) -> Attempts:
    """Servo `ep` with `run()` (one servo run from the current grasp, returning its record);
    after a miss that ended at or above `regrasp.regrasp_above` x the loop's tolerance, when
    the selector ranks points, let go and grasp its next-best point at least
    `regrasp.regrasp_radius_mm` from those tried (`regrasp_elsewhere`), up to
    `regrasp.regrasps` times. With `regrasp.return_to_best`, when the last attempt missed and
    an earlier one had ended closer, let go once more and servo again from that attempt's
    grasp: the episode ends at the best grasp it found instead of the last one tried.

    A goal that starts below the loop's tolerance is never re-grasped (nothing to do). Every
    decision reads the final clouds against the goal only, so it is no oracle.
    """
    radius = regrasp.regrasp_radius_mm / 1e3
    elsewhere = None
    if selector is not None and getattr(selector, "ranks", False):
        elsewhere = lambda tried: regrasp_elsewhere(world, ep, selector, tried, radius)  # noqa: E731

    def again(point: np.ndarray) -> None:
        ep.grasp_point, ep.start_state = grasp_from_rest(world, ep, point)

    return regrasp_attempts(run, lambda: ep.grasp_point, regrasp, loop_tol, elsewhere, again)


def regrasp_attempts(
    run: Callable[[], Any],
    grasped: Callable[[], Any],
    regrasp: Regrasp,
    loop_tol: float,
    elsewhere: Callable[[list[Any]], bool] | None,
    again: Callable[[Any], None],
) -> Attempts:
    """The re-grasp rule of `servo_with_regrasps`, for one grasp point or a pair: `run()` servoes
    from the current grasp, `grasped()` is that grasp, `elsewhere(tried)` lets go and grasps
    the selector's next best away from `tried` (False: none left; None: the method cannot
    re-grasp), `again(grasp)` lets go and grasps `grasp` again (the return to the best)."""
    rec = run()
    below = bool(rec.chamfer_paper[0] < loop_tol)
    records, tried = [rec], [grasped()]
    while (
        not rec.success
        and rec.chamfer_paper[-1] >= regrasp.regrasp_above * loop_tol
        and not below
        and len(records) <= regrasp.regrasps
        and elsewhere is not None
        and elsewhere(tried)
    ):
        tried.append(grasped())
        rec = run()
        records.append(rec)
    finals = [r.chamfer_paper[-1] for r in records]
    best = int(np.argmin(finals))
    if regrasp.return_to_best and not rec.success and finals[best] < finals[-1]:
        again(tried[best])
        tried.append(grasped())
        records.append(run())
        return Attempts(records, tried, below, True)
    return Attempts(records, tried, below, False)


def _object_goals(
    world: SimWorld,
    shape: str,
    stiffness_kpa: int,
    inside: bool,
    n_objects: int,
    goals_per_object: int,
    seed: int,
    target_vertices: int,
    objects: ObjectOptions | None,
    skip: Callable[[int, int], bool] | None,
) -> Iterator[tuple[int, int, ObjectSpec, Observation, dict, np.ndarray, Any, np.random.Generator]]:
    """The goal plan shared by one- and two-arm episodes: per object and goal not skipped,
    (object, goal, params, initial view, rest state, candidates, offset range, goal rng), the
    world reset once per object and back at its rest state for each goal."""
    for i in range(n_objects):
        ss = np.random.SeedSequence(seed, spawn_key=(int(inside), i))
        rng = np.random.default_rng(ss)
        params = (objects or ObjectOptions()).sample(
            shape, stiffness_kpa, inside, rng, target_vertices
        )
        world_seed = int(rng.integers(2**31))
        if skip is not None and all(skip(i, g) for g in range(goals_per_object)):
            continue
        initial = world.reset(params, seed=world_seed)
        rest = world.get_state()
        candidates = graspable_points(world)
        m = target_offset_range(params)
        for g in range(goals_per_object):
            if skip is not None and skip(i, g):
                continue
            grng = np.random.default_rng(
                np.random.SeedSequence(seed, spawn_key=(int(inside), i, g))
            )
            world.set_state(rest)
            yield i, g, params, initial, rest, candidates, m, grng


def _turn(turn_max_deg: float, rng: np.random.Generator) -> Callable[[], np.ndarray] | None:
    """A goal's turn draw (`sample_turn`, from `rng`) for `turn_max_deg` > 0, else None."""
    if not turn_max_deg > 0:
        return None
    return lambda: sample_turn(turn_max_deg, rng)


def goal_episodes(
    world: SimWorld,
    shape: str,
    stiffness_kpa: int,
    inside: bool,
    n_objects: int,
    goals_per_object: int,
    seed: int,
    target_vertices: int = 500,
    mp_selector: Selector | None = None,
    objects: ObjectOptions | None = None,
    skip: Callable[[int, int], bool] | None = None,
    turn_max_deg: float = 0.0,
) -> Iterator[GoalEpisode]:
    """Yield episodes object by object; each goal has its own manipulation point and target.

    `objects` (`--object` ...) replaces the `shape` primitive by another family or a mesh file.

    Seeds come from (seed, inside, object, goal) so every method sees the same goals. The goal
    is made by grasping the oracle point; with `mp_selector`, the episode then re-grasps the
    point the selector picks from the initial and goal clouds (starting from the rest state).

    `skip(object_index, goal_index)` True leaves that goal out (a resumed evaluation's finished
    rows); the others are the same goals as without it, and an object whose goals are all
    skipped is not simulated.

    `turn_max_deg` > 0 (a world with `full_tool_pose`): each goal also turns the tool by
    `sample_turn(turn_max_deg)`, drawn after the offset; 0 draws nothing more.
    """
    for i, g, params, initial, rest, candidates, m, grng in _object_goals(
        world, shape, stiffness_kpa, inside, n_objects, goals_per_object, seed,
        target_vertices, objects, skip,
    ):  # fmt: skip
        goal = build_goal(world, m, grng, turn=_turn(turn_max_deg, grng))
        ep = GoalEpisode(
            i,
            g,
            params,
            goal.manipulation_point,
            goal.cloud,
            goal.tool_position,
            goal.start_state,
            rest_state=rest,
            initial=initial,
            goal_organized=goal.organized,
            candidates=candidates,
            grasp_point=goal.manipulation_point.copy(),
            goal_state=goal.state,
            oracle_start_state=goal.start_state,
            goal_turn=goal.turn,
            goal_tool_rotation=goal.tool_rotation,
        )
        if mp_selector is not None:
            ep.selection = mp_selector.select(ep.mp_inputs())
            ep.mp_method = ep.selection.method
            ep.grasp_point, ep.start_state = grasp_from_rest(world, ep, ep.selection.point)
        yield ep


# -- two arms ---------------------------------------------------------------------------------

PAIR_ORACLE = "oracle"
"""The pair method that grasps the goal's two true points (evaluations only: it reads the
simulator's goal, not the clouds); only ever used when asked for by this name."""


@dataclass
class TwoArmEpisode:
    """One prepared two-arm episode; the world is left grasped by both arms at the start."""

    goal: TwoArmGoal
    rest_state: dict
    """The settled object before any grasp (re-grasp another pair from here)."""
    initial: Observation
    """The camera's view of the rest state (what a pair selector sees besides the goal)."""
    candidates: np.ndarray
    """Graspable surface points at rest (free, upward-facing)."""
    grasp_points: np.ndarray
    """(2, 3) the points held in `start_state`, arm 0's then arm 1's."""
    start_state: dict
    """Both arms grasping at `grasp_points`, un-deformed: where servoing starts."""
    pair_method: str = PAIR_ORACLE
    """What chose the pair: a `control.pair_selection.PAIR_SELECTORS` name, or `oracle`."""
    selection: PairSelection | None = None
    """What the selector chose and why (None: the oracle's pair)."""
    min_separation: float = 0.05
    """Metres between the two grasp points, at least (the selector's and any fallback's)."""
    pair_order: str = DEFAULT_PAIR_ORDER
    """Which arm takes which chosen point (`arm_order`)."""
    object_index: int = 0
    goal_index: int = 0
    params: ObjectSpec | None = None
    """The object (set by `two_arm_goal_episodes`)."""

    @property
    def goal_cloud(self) -> np.ndarray:
        return self.goal.cloud

    @property
    def mp_errors_mm(self) -> np.ndarray:
        """(2,) each grasped point's distance (mm) to the goal's point it stands for, under the
        assignment of the goal's two points to the arms that is closer in total."""
        truth = self.goal.manipulation_points
        straight = np.linalg.norm(self.grasp_points - truth, axis=1)
        swapped = np.linalg.norm(self.grasp_points - truth[::-1], axis=1)
        return (straight if straight.sum() <= swapped.sum() else swapped) * 1e3

    def pair_inputs(
        self, exclude: np.ndarray | None = None, exclude_radius: float = REGRASP_RADIUS_MM / 1e3
    ) -> PairInputs:
        """The pair selector's inputs: the two clouds and the candidates (and the points tried)."""
        from deformernet.control.pair_selection import PairInputs

        return PairInputs(
            initial_cloud=self.initial.cloud,
            goal_cloud=self.goal.cloud,
            candidates=self.candidates,
            min_separation=self.min_separation,
            exclude=exclude,
            exclude_radius=exclude_radius,
        )


PAIR_ORDERS = ("wider-gap", "as-chosen")
"""How a chosen pair is given to the arms (`arm_order`)."""


def arm_order(world: SimWorld, points: np.ndarray, order: str = DEFAULT_PAIR_ORDER) -> np.ndarray:
    """`points` (2, 3) in the order arm 0, arm 1 first try them: `as-chosen` keeps the
    selector's order; `wider-gap` (default) takes the order whose instruments, straight from
    each arm's remote centre to its point, pass farther apart (`sim.arms.instrument_gap`).

    The pair selectors know nothing of the arms, and the two-arm model sees only the clouds,
    so it learned the assignment its data mostly had: the instruments not crossed. A crossed
    assignment is still accepted at the grasp when the instruments clear, but its moves are
    then blocked far more often (measured in docs/performance.md)."""
    if order not in PAIR_ORDERS:
        raise ValueError(f"pair order: {order!r}; choose one of {PAIR_ORDERS}")
    pts = np.asarray(points, dtype=np.float64)
    if order == "as-chosen":
        return pts
    (r0, _), (r1, _) = world.instrument_segments()
    jaw = world.config.jaw_radius
    straight = instrument_gap((r0, r1), (pts[0], pts[1]), jaw)
    swapped = instrument_gap((r0, r1), (pts[1], pts[0]), jaw)
    return pts[::-1].copy() if swapped > straight else pts


def grasp_pair(
    world: SimWorld,
    rest_state: dict,
    candidates: np.ndarray,
    points: np.ndarray,
    min_separation: float,
    keep: np.ndarray | None = None,
    order: str = DEFAULT_PAIR_ORDER,
) -> tuple[np.ndarray, dict]:
    """Restore `rest_state` and grasp the pair `points` in the `arm_order` given by `order`
    (arm 0 the first point, arm 1 the second), each point or else the nearest candidate (where
    `keep` is True) the world accepts, the second at least `min_separation` from the first;
    when no such pair is accepted, the same with the points swapped between the arms (the
    world refuses a point out of an arm's reach, or one that would bring the instruments too
    close). Returns ((2, 3) points held, arm 0's first; the start state). NoReachableCandidate
    when neither order works."""
    cand = candidates if keep is None else candidates[keep]
    pts = arm_order(world, points, order)  # the remote centres only: any state will do
    last = ""
    for first, second in ((pts[0], pts[1]), (pts[1], pts[0])):
        world.set_state(rest_state)
        try:
            a = _grasp_first_reachable(world, cand, first, arm=0)
            far = cand[np.linalg.norm(cand - a, axis=1) >= min_separation]
            apart = bool(np.linalg.norm(second - a) >= min_separation)
            b = _grasp_first_reachable(world, far, second, arm=1, itself=apart)
        except NoReachableCandidate as exc:
            last = str(exc)
            continue
        return np.stack([a, b]), world.get_state()
    raise NoReachableCandidate(f"no pair near the selected points can be grasped ({last})")


def pair_method_for(mp_method: str) -> str:
    """The pair method a command's `--mp-method` asks for when the model has two arms: `auto`
    is `DEFAULT_PAIR_METHOD` (both points chosen together from the clouds), `oracle` the goal's own
    pair; a one-point method is refused in one line."""
    if mp_method not in ("auto", PAIR_ORACLE):
        raise ValueError(
            f"--mp-method {mp_method}: chooses one point; a two-arm model's pair is chosen from "
            f"the clouds (auto: {DEFAULT_PAIR_METHOD}), or is the goal's own (oracle)"
        )
    return PAIR_ORACLE if mp_method == PAIR_ORACLE else DEFAULT_PAIR_METHOD


def resolve_pair_method(
    pair: str | PairSelector, params: ObjectSpec | None = None
) -> PairSelector | None:
    """A pair selector from a registered name (`pair-coverage`, `pair-predictor`) or as given;
    None for `oracle`, the goal's own pair."""
    if not isinstance(pair, str):
        return pair
    if pair == PAIR_ORACLE:
        return None
    from deformernet.control.manipulation_point import SelectorRequest
    from deformernet.control.pair_selection import build_pair_selector

    shape = params.family if params is not None else "box"
    kpa = params.stiffness_kpa if params is not None and params.stiffness_kpa else 5
    return build_pair_selector(pair, SelectorRequest(shape, int(kpa)))[0]


def two_arm_episode(
    world: SimWorld,
    params: ObjectSpec,
    rng: np.random.Generator,
    pair: str | PairSelector = DEFAULT_PAIR_METHOD,
    *,
    world_seed: int = 0,
    offset_range: np.ndarray | float | None = None,
    min_separation: float | None = None,
    pair_order: str = DEFAULT_PAIR_ORDER,
) -> tuple[TwoArmEpisode, PairSelector | None]:
    """Reset `world` (two arms) to `params`, make a two-arm goal (`build_two_arm_goal`: two
    points grasped and moved, drawn from `rng`), then grasp the pair that `pair` chooses from
    the initial and goal clouds (`grasp_pair`), or with `oracle` the goal's two points.

    `offset_range` (m): the goal's offsets (default `target_offset_range(params)`);
    `min_separation` (m): between the chosen points (default the pair selectors',
    `MIN_SEPARATION_MM`); `pair_order`: which arm takes which chosen point (`arm_order`).
    Returns the episode, left grasped at its start, and the selector (None for the oracle)
    for the re-grasps of `servo_two_arm_with_regrasps`.
    """
    initial = world.reset(params, seed=world_seed)
    rest = world.get_state()
    candidates = graspable_points(world)
    m = target_offset_range(params) if offset_range is None else offset_range
    goal = build_two_arm_goal(world, m, rng)
    selector = resolve_pair_method(pair, params)
    ep = _grasp_two_arm(
        world, goal, rest, initial, candidates, selector, min_separation, pair_order
    )
    return ep, selector


def _grasp_two_arm(
    world: SimWorld,
    goal: TwoArmGoal,
    rest: dict,
    initial: Observation,
    candidates: np.ndarray,
    selector: PairSelector | None,
    min_separation: float | None,
    pair_order: str = DEFAULT_PAIR_ORDER,
) -> TwoArmEpisode:
    """The episode of `goal`, grasped by the pair `selector` chooses (None: the goal's own)
    in the `arm_order` `pair_order`."""
    from deformernet.control.pair_selection import MIN_SEPARATION_MM

    sep = MIN_SEPARATION_MM / 1e3 if min_separation is None else float(min_separation)
    ep = TwoArmEpisode(
        goal,
        rest,
        initial,
        candidates,
        goal.manipulation_points.copy(),
        goal.start_state,
        min_separation=sep,
        pair_order=pair_order,
    )
    if selector is None:
        world.set_state(goal.start_state)
        return ep
    ep.selection = selector.select(ep.pair_inputs())
    ep.pair_method = ep.selection.method
    ep.grasp_points, ep.start_state = grasp_pair(
        world, rest, candidates, ep.selection.points, sep, order=pair_order
    )
    return ep


def two_arm_goal_episodes(
    world: SimWorld,
    shape: str,
    stiffness_kpa: int,
    inside: bool,
    n_objects: int,
    goals_per_object: int,
    seed: int,
    target_vertices: int = 500,
    pair_selector: PairSelector | None = None,
    objects: ObjectOptions | None = None,
    skip: Callable[[int, int], bool] | None = None,
    turn_max_deg: float = 0.0,
    pair_order: str = DEFAULT_PAIR_ORDER,
) -> Iterator[TwoArmEpisode]:
    """`goal_episodes` for a two-arm world: the same objects and seeds, each goal made by
    `build_two_arm_goal` (with `turn_max_deg` > 0 each arm also turned by its own
    `sample_turn`), then grasped by the pair `pair_selector` chooses (None: the goal's own,
    the oracle), in the `arm_order` `pair_order`."""
    for i, g, params, initial, rest, candidates, m, grng in _object_goals(
        world, shape, stiffness_kpa, inside, n_objects, goals_per_object, seed,
        target_vertices, objects, skip,
    ):  # fmt: skip
        turns = None if not turn_max_deg > 0 else (_turn(turn_max_deg, grng),) * 2
        goal = build_two_arm_goal(world, m, grng, turns=turns)
        ep = _grasp_two_arm(world, goal, rest, initial, candidates, pair_selector, None, pair_order)
        ep.object_index, ep.goal_index, ep.params = i, g, params
        yield ep


def regrasp_pair_elsewhere(
    world: SimWorld,
    ep: TwoArmEpisode,
    selector: PairSelector,
    tried: list[np.ndarray],
    radius: float,
) -> bool:
    """After a miss: let both arms go (the rest state) and grasp the selector's next-best pair,
    both points at least `radius` (m) from every point either arm tried (`PairInputs.exclude`);
    False when no such pair is left or none can be grasped. `ep` then holds the new grasp."""
    from deformernet.control.pair_selection import NoPairLeft

    inputs = ep.pair_inputs(np.concatenate(tried).reshape(-1, 3), radius)
    try:
        ep.selection = selector.select(inputs)
    except NoPairLeft:
        return False
    far = inputs.allowed(inputs.candidates)[0]  # the fallbacks keep away from the tried too
    try:
        ep.grasp_points, ep.start_state = grasp_pair(
            world,
            ep.rest_state,
            ep.candidates,
            ep.selection.points,
            ep.min_separation,
            far,
            ep.pair_order,
        )
    except NoReachableCandidate:
        return False
    return True


def servo_two_arm_with_regrasps(
    world: SimWorld,
    run: Callable[[], Any],
    ep: TwoArmEpisode,
    selector: PairSelector | None,
    regrasp: Regrasp,
    loop_tol: float,
) -> Attempts:
    """`servo_with_regrasps` for a pair: servo with `run()` (both arms, from the current grasp);
    after a miss, let go with both and grasp the selector's next-best pair away from every
    point tried (`regrasp_pair_elsewhere`), up to `regrasp.regrasps` times, and with
    `regrasp.return_to_best` end at the best attempt's pair. The oracle (no selector) grasps
    once. `Attempts.tried` holds each attempt's (2, 3) pair; `two_arm_rows` makes the rows."""
    radius = regrasp.regrasp_radius_mm / 1e3
    elsewhere = None
    if selector is not None:
        elsewhere = lambda tried: regrasp_pair_elsewhere(world, ep, selector, tried, radius)  # noqa: E731

    def again(points: np.ndarray) -> None:
        ep.grasp_points, ep.start_state = grasp_pair(
            world, ep.rest_state, ep.candidates, points, 0.0, order="as-chosen"
        )

    grasped = lambda: ep.grasp_points.copy()  # noqa: E731
    return regrasp_attempts(run, grasped, regrasp, loop_tol, elsewhere, again)


def two_arm_rows(ep: TwoArmEpisode, attempts: Attempts) -> list[dict[str, Any]]:
    """One JSON-ready row per servo attempt, each naming the method that chose its grasp."""
    rows = []
    last = len(attempts.records) - 1
    for k, (rec, pts) in enumerate(zip(attempts.records, attempts.tried, strict=True)):
        rows.append(
            {
                "attempt": k,
                "pair_method": ep.pair_method,
                "grasp_points": np.asarray(pts).round(6).tolist(),
                "separation_mm": float(np.linalg.norm(pts[0] - pts[1]) * 1e3),
                "return_to_best": bool(attempts.returned_to_best and k == last),
                "result": k == last,
                "blocked_moves": int(sum(rec.blocked)),
                **rec.summary(),
            }
        )
    return rows
