"""Test episodes as the paper builds them: an object, a manipulation point and a goal shape made
by moving the grasped point to a random target (`deformernet.sim.goals.build_goal`, exactly as
in training), then the start restored.

Shared by every evaluation command so that methods compare on identical goals. With an
`mp_selector` the grasp is chosen from the initial and goal clouds instead (see
`deformernet.control.manipulation_point`) and the episode starts grasped at that point.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from deformernet.control.config import Regrasp
from deformernet.sim.goals import build_goal
from deformernet.sim.objects import ObjectOptions, ObjectSpec, target_offset_range
from deformernet.sim.world import Observation, SimWorld

if TYPE_CHECKING:  # the selectors pull in torch; plain goal episodes do not need it
    from deformernet.control.manipulation_point import MPInputs, MPSelection, Selector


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
    order = np.argsort(((candidates - np.asarray(point)) ** 2).sum(axis=1), kind="stable")
    last = "no candidates"
    for p in [np.asarray(point, dtype=np.float64), *candidates[order]]:
        world.set_state(rest_state)
        try:
            world.grasp(p)
        except ValueError as exc:
            last = str(exc)
            continue
        return np.asarray(p, dtype=np.float64).copy(), world.get_state()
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
    rec = run()
    below = bool(rec.chamfer_paper[0] < loop_tol)
    records, tried = [rec], [ep.grasp_point]
    while (
        not rec.success
        and rec.chamfer_paper[-1] >= regrasp.regrasp_above * loop_tol
        and not below
        and len(records) <= regrasp.regrasps
        and selector is not None
        and getattr(selector, "ranks", False)
        and regrasp_elsewhere(world, ep, selector, tried, regrasp.regrasp_radius_mm / 1e3)
    ):
        tried.append(ep.grasp_point)
        rec = run()
        records.append(rec)
    finals = [r.chamfer_paper[-1] for r in records]
    best = int(np.argmin(finals))
    if regrasp.return_to_best and not rec.success and finals[best] < finals[-1]:
        ep.grasp_point, ep.start_state = grasp_from_rest(world, ep, tried[best])
        tried.append(ep.grasp_point)
        records.append(run())
        return Attempts(records, tried, below, True)
    return Attempts(records, tried, below, False)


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
) -> Iterator[GoalEpisode]:
    """Yield episodes object by object; each goal has its own manipulation point and target.

    `objects` (`--object` ...) replaces the `shape` primitive by another family or a mesh file.

    Seeds come from (seed, inside, object, goal) so every method sees the same goals. The goal
    is made by grasping the oracle point; with `mp_selector`, the episode then re-grasps the
    point the selector picks from the initial and goal clouds (starting from the rest state).

    `skip(object_index, goal_index)` True leaves that goal out (a resumed evaluation's finished
    rows); the others are the same goals as without it, and an object whose goals are all
    skipped is not simulated.
    """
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
            goal = build_goal(world, m, grng)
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
            )
            if mp_selector is not None:
                ep.selection = mp_selector.select(ep.mp_inputs())
                ep.mp_method = ep.selection.method
                ep.grasp_point, ep.start_state = grasp_from_rest(world, ep, ep.selection.point)
            yield ep
