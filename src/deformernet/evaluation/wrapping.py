"""`deformernet evaluate wrapping`: two-arm tissue wrapping on random vessel placements.

Each placement (`sim.wrapping_scene.sample_vessel`) starts from the same flat sheet; a draw
whose inferred goal does not itself cover 95 % of the vessel (the sheet too short to wrap it
from there) is redrawn and counted. The controller (`control.wrapping`) sees the camera cloud and
the vessel it is given, grasps the free edge with both arms and carries it round the vessel.
Success: the vessel's upper half covered (`wrap_coverage`) >= 95 %. `--video` records the first
placement as a GIF or MP4 (the camera view, the goal cloud in red); `--view rerun` logs every
placement's waypoints to Rerun.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np

from deformernet.config import (
    COUNT,
    OUT_DIR,
    OUT_FILE,
    SEED,
    TARGET_VERTICES,
    Range,
)
from deformernet.control.wrapping import WrapConfig, carry_round, plan_wrap
from deformernet.evaluation.plots import coverage_bars
from deformernet.evaluation.retraction import caption_frame, write_video
from deformernet.evaluation.runner import EvaluationRun, write_results_json
from deformernet.evaluation.view import ViewOptions, check_view_options, make_viewer
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.world import SimulationDiverged, SimWorld, WorldConfig
from deformernet.sim.wrapping_scene import (
    COVERAGE_SUCCESS,
    coverage,
    place_vessel,
    sample_vessel,
    sheet_params,
    world_vessel,
    wrap_coverage,
    wrap_goal,
    wrapping_world_config,
)


@dataclass
class EvaluateWrappingConfig(ViewOptions):
    """Wrap a tissue sheet round random vessel placements with two arms; results.json."""

    placements: Annotated[int, COUNT] = 20
    """Random vessel placements (radius, yaw and position: docs/retraction.md)."""
    seed: Annotated[int, SEED] = 0
    """Placement i is drawn from SeedSequence(seed, spawn_key=(i, k)): the first draw k whose
    inferred goal covers the vessel (a vessel too far out for the sheet to wrap is redrawn)."""
    young: Annotated[float, Range(gt=0, le=1e9)] = 5000.0
    """The sheet's Young's modulus (Pa)."""
    target_vertices: Annotated[int, TARGET_VERTICES] = 300
    out: Annotated[Path, OUT_DIR] = Path("eval_wrapping")
    """results.json, coverage.png and the resolved config."""
    video: Annotated[Path | None, OUT_FILE] = None
    """Record the first placement to this .gif or .mp4 (when a rerun resumes after it, it is
    not run again and no video is written)."""
    progress: bool = True
    """A progress bar over the placements (--no-progress: none, e.g. in logs)."""
    wrap: WrapConfig = field(default_factory=WrapConfig)
    world: WorldConfig = field(default_factory=lambda: wrapping_world_config(arms=2))

    def validate(self) -> None:
        self.wrap.validate()
        if self.world.arms != 2:
            raise ValueError(f"--world.arms: wrapping uses two arms, got {self.world.arms}")
        if self.video is not None and self.video.suffix.lower() not in (".gif", ".mp4"):
            raise ValueError(f"--video: {self.video} must end in .gif or .mp4")


MAX_REDRAWS = 50
"""Draws of one placement at most before the evaluation gives up (`_placement`)."""


def _placement(world: SimWorld, rest: dict, seed: int, i: int) -> tuple[int, float]:
    """Restore the flat sheet and move the vessel to placement i: the first draw (from
    SeedSequence(seed, spawn_key=(i, k)), k = 0, 1, ...) whose inferred goal covers the vessel
    (`_goal_coverage` >= 95 %), i.e. where the sheet is long enough to wrap it at all; returns
    how many draws were refused first and that goal's coverage."""
    world.set_state(rest)
    for k in range(MAX_REDRAWS):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i, k)))
        place_vessel(world, sample_vessel(rng))
        goal_cov = _goal_coverage(world)
        if goal_cov >= COVERAGE_SUCCESS:
            return k, goal_cov
    raise RuntimeError(f"placement {i}: no vessel draw in {MAX_REDRAWS} the sheet can wrap")


def _goal_coverage(world: SimWorld) -> float:
    """Coverage the inferred goal itself gives (the sheet's rest mesh wrapped by `wrap_goal`):
    what the task asks for at most, for the record."""
    vessel = world_vessel(world)
    mesh = world.scene.mesh
    return coverage(vessel, wrap_goal(vessel, world.vertex_positions()), mesh.boundary_faces())


def _frame(world: SimWorld, goal: np.ndarray, text: str) -> np.ndarray:
    """The camera view with the goal cloud's points in red and a caption."""
    rgb = world.render_rgb().copy()
    uv = np.rint(world.project_to_image(goal)).astype(np.int64)
    h, w = rgb.shape[:2]
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    rgb[uv[ok, 1], uv[ok, 0]] = (230, 40, 40)
    return caption_frame(rgb, text, 2)


def wrap_episode(
    world: SimWorld, cfg: EvaluateWrappingConfig, frames: list | None = None, viewer=None
) -> dict:
    """One wrap from the world's current (flat, placed) state; `frames` collects the camera
    view after each waypoint, `viewer` (a `StepViewer`) logs each, when given."""
    vessel = world_vessel(world)
    camera = SimCamera(world)
    cloud = camera.object_cloud()
    plan = plan_wrap(cloud, vessel, cfg.wrap)
    goal = plan.goal
    world.grasp(plan.grasps[0], arm=0)
    world.grasp(plan.grasps[1], arm=1)
    robot = SimRobot(world)
    trace = [wrap_coverage(world)]
    reached, blocked = [], []
    if frames is not None:
        frames.append(_frame(world, goal, f"grasped: coverage {100 * trace[0]:.1f}%"))
    if viewer is not None:
        viewer.start(goal)
        viewer.step(0, cloud, None, robot.tool_positions(), 100 * trace[0])
    for k, target in enumerate(plan.waypoints):
        before = robot.tool_positions()
        r, b = carry_round(robot, target[None], cfg.wrap)
        reached += r
        blocked += b
        trace.append(wrap_coverage(world))
        if frames is not None:
            frames.append(_frame(world, goal, f"waypoint {k + 1}: coverage {100 * trace[-1]:.1f}%"))
        if viewer is not None:
            tools = robot.tool_positions()
            viewer.step(k + 1, camera.object_cloud(), tools - before, tools, 100 * trace[-1])
    final = trace[-1]
    return {
        "vessel": {
            "center": list(vessel.center),
            "axis": list(vessel.axis),
            "radius": vessel.radius,
            "length": vessel.length,
        },
        "grasps": plan.grasps.tolist(),
        "goal_angles_deg": plan.goal_angles_deg.tolist(),
        "coverage_trace": trace,
        "final_coverage": final,
        "success": bool(final >= COVERAGE_SUCCESS),
        "reached": reached,
        "blocked_moves": int(sum(blocked)),
        "grasp_error_mm": 1e3 * max(world.grasp_error(0), world.grasp_error(1)),
    }


def evaluate_wrapping(cfg: EvaluateWrappingConfig) -> dict[str, Any]:
    """Every placement from the same settled flat sheet; writes results.json and coverage.png."""
    cfg.validate()
    check_view_options(cfg)
    plan = [str(i) for i in range(cfg.placements)]
    with EvaluationRun(
        "evaluate wrapping",
        cfg,
        cfg.out,
        plan,
        progress=cfg.progress,
        desc="placements",
        unit="placement",
        ignored=("video",),
    ) as run:
        world = run.closing(SimWorld(cfg.world))
        world.reset(sheet_params(cfg.young, cfg.target_vertices), seed=cfg.seed)
        rest = world.get_state()
        viewer = make_viewer(cfg, "wrapping", scalar="coverage_percent")
        if viewer is not None:
            run.closing(viewer)
        if cfg.video is not None and run.done("0"):
            run.note(f"--video: placement 0 finished in an earlier run; {cfg.video} not written")
        for i in range(cfg.placements):
            if run.done(str(i)):
                continue
            redrawn, goal_cov = _placement(world, rest, cfg.seed, i)
            t0 = time.perf_counter()
            frames = [] if (cfg.video is not None and i == 0) else None
            try:
                ep = wrap_episode(world, cfg, frames, viewer)
            except SimulationDiverged as exc:
                ep = {"success": False, "final_coverage": None, "stop_reason": f"diverged: {exc}"}
            ep.update(goal_coverage=goal_cov, index=i, redrawn=redrawn)
            ep["seconds"] = time.perf_counter() - t0
            run.add(str(i), ep, coverage=f"{ep['final_coverage'] or 0:.3f}")
            if frames:
                write_video(frames + frames[-1:] * 2, cfg.video, 2.0)
            world.release(0)
            world.release(1)
    episodes = run.rows
    results = run.results(
        {
            **summarise(episodes),
            "seed": cfg.seed,
            "metric_notes": {
                "final_coverage": "share of rays cast outward from the vessel's upper half (over "
                "the sheet's width less 5 mm at each end) that meet the tissue's surface mesh "
                "within 1 cm, after the last waypoint; success at >= 0.95",
                "goal_coverage": "the same for the goal inferred from the vessel (the rest mesh "
                "wrapped by wrap_goal): what the goal itself covers; draws under 0.95 are "
                "redrawn (redrawn: how many)",
                "grasps": "chosen from the camera cloud of the flat sheet (control.wrapping)",
            },
        }
    )
    write_results_json(cfg.out, results)
    coverage_bars(episodes, cfg.out / "coverage.png", COVERAGE_SUCCESS)
    return results


def summarise(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate and coverage statistics over the placements."""
    finals = [e["final_coverage"] for e in episodes if e.get("final_coverage") is not None]
    return {
        "placements": len(episodes),
        "successes": int(sum(e["success"] for e in episodes)),
        "success_rate": float(np.mean([e["success"] for e in episodes])) if episodes else 0.0,
        "median_final_coverage": float(np.median(finals)) if finals else None,
        "min_final_coverage": float(np.min(finals)) if finals else None,
        "mean_seconds_per_placement": float(np.mean([e["seconds"] for e in episodes]))
        if episodes
        else 0.0,
        "success_coverage": COVERAGE_SUCCESS,
        "redrawn": int(sum(e.get("redrawn", 0) for e in episodes)),
    }


__all__ = [
    "EvaluateWrappingConfig",
    "evaluate_wrapping",
    "summarise",
    "wrap_episode",
]
