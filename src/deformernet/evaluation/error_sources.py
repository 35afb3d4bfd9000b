"""Where a servo episode's final error comes from (`evaluate generalization --error-sources`).

A simulator-only diagnostic: it reads what only the simulator knows (the tool position that made
the goal, the goal's settled state), so it runs only when asked for by name and only from the
grasp that made the goal (`--mp-method oracle`), where "the move still to go" is defined: the
goal's tool position minus the tool's. Per episode it records

- **model error**: at every observation, the network's predicted move against the true move
  still to go (mm), with the distance to go;
- **sensing floor**: chamfer_paper between two observations of the goal's own settled state
  (the camera's noise and the cloud sampling; zero for a noiseless camera);
- **reachability**: chamfer_paper after one straight move of the tool from the start to the
  goal's tool position (the goal as the arm's controller reproduces it);
- **the move that was left**: from where the episode stopped, chamfer_paper after one move of
  the tool to the goal's tool position.

A miss (final chamfer_paper at or above the loop's tolerance) is then put down to one cause, in
this order: `sensing` (the floor is above the tolerance), `unreachable` (the straight move does
not reach it either), `stop_rule` (the loop stopped for want of progress or on a small predicted
move, while the move left would have reached the goal), `model` (it ran out of steps or time
with that move still open), `path` (not even the move left reaches it: the object took another
path to a shape the tool position alone does not undo).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from deformernet.control.servo import EpisodeRecord, ShapeServo, observe_cloud
from deformernet.geometry.chamfer import chamfer_paper
from deformernet.geometry.sampling import resample_cloud
from deformernet.sim.world import SimWorld

CAUSES = ("sensing", "unreachable", "stop_rule", "model", "path")
"""Causes of a miss, in the order they are tested."""

DISTANCE_BINS_MM = (0.0, 3.0, 6.0, 12.0, 25.0, float("inf"))
"""Distance-to-go bins of the model-error table (mm)."""


def _chamfer_after_move(servo: ShapeServo, goal: np.ndarray, target: np.ndarray) -> float:
    """chamfer_paper to `goal` after one tool move to `target` from where the tool is."""
    delta = np.asarray(target, dtype=np.float64) - servo.robot.tool_position()
    servo.robot.move_tool(delta, servo.config.move_time_limit_s)
    return chamfer_paper(goal, observe_cloud(servo.camera, servo.config.cloud_points))


def miss_cause(
    final: float, floor: float, reach: float, left: float, stop_reason: str, tolerance: float
) -> str | None:
    """The cause of a miss (module doc), None for a success: chamfer_paper values of the final
    observation, the sensing floor, the straight move and the move left."""
    if final < tolerance:
        return None
    if floor >= tolerance:
        return "sensing"
    if reach >= tolerance:
        return "unreachable"
    if left < tolerance:
        return "stop_rule" if stop_reason.startswith("no_progress") else "model"
    return "path"


def diagnose(
    servo: ShapeServo,
    world: SimWorld,
    goal_cloud: np.ndarray,
    goal_state: dict,
    goal_tool_position: np.ndarray,
    start_state: dict,
    record: EpisodeRecord,
    tolerance: float,
) -> dict[str, Any]:
    """The error-source columns of one episode servoed from the goal's own grasp (module doc).

    Call it right after `servo.run(goal_cloud)` returned `record`; it changes the world's state
    (the caller restores what it needs next).
    """
    goal = resample_cloud(goal_cloud, servo.config.cloud_points)
    target = np.asarray(goal_tool_position, dtype=np.float64)
    steps = []
    for cloud, tool in zip(record.clouds, record.tool_path, strict=True):
        to_go = (target - tool) * 1e3
        err = servo.predict(cloud, goal) * 1e3 - to_go
        steps.append([float(np.linalg.norm(to_go)), float(np.linalg.norm(err))])
    final = record.chamfer_paper[-1]
    left = _chamfer_after_move(servo, goal, target)  # from where the episode stopped
    world.set_state(goal_state)
    first = observe_cloud(servo.camera, servo.config.cloud_points)
    floor = chamfer_paper(first, observe_cloud(servo.camera, servo.config.cloud_points))
    world.set_state(start_state)
    reach = _chamfer_after_move(servo, goal, target)
    cause = miss_cause(final, floor, reach, left, record.stop_reason, tolerance)
    return {
        "model_error_steps": steps,
        "sensing_floor_chamfer_paper": floor,
        "reach_chamfer_paper": reach,
        "move_left_chamfer_paper": left,
        "final_to_go_mm": steps[-1][0],
        "miss_cause": cause,
    }


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def summarize_error_sources(episodes: list[dict], tolerance: float) -> dict[str, Any]:
    """The table over the episodes that carry the columns: misses by cause, the model's error
    against the distance to go, the sensing floor and reachability."""
    rows = [e for e in episodes if "miss_cause" in e]
    misses = [e for e in rows if e["miss_cause"] is not None]
    steps = np.array([s for e in rows for s in e["model_error_steps"]], dtype=np.float64)
    bins = []
    for lo, hi in zip(DISTANCE_BINS_MM[:-1], DISTANCE_BINS_MM[1:], strict=True):
        sel = steps[(steps[:, 0] >= lo) & (steps[:, 0] < hi)] if len(steps) else steps
        bins.append(
            {
                "to_go_mm": [lo, hi if np.isfinite(hi) else None],
                "observations": int(len(sel)),
                "median_error_mm": _median(sel[:, 1].tolist()) if len(sel) else None,
                "median_relative_error": _median((sel[:, 1] / np.maximum(sel[:, 0], 1e-6)).tolist())
                if len(sel)
                else None,
            }
        )
    return {
        "tolerance_chamfer_paper": tolerance,
        "episodes": len(rows),
        "misses": len(misses),
        "miss_causes": {c: sum(e["miss_cause"] == c for e in misses) for c in CAUSES},
        "stop_reasons_of_misses": {
            r: sum(e["stop_reason"] == r for e in misses)
            for r in sorted({e["stop_reason"] for e in misses})
        },
        "median_final_to_go_mm_of_misses": _median([e["final_to_go_mm"] for e in misses]),
        "model_error_by_distance": bins,
        "median_sensing_floor_chamfer_paper": _median(
            [e["sensing_floor_chamfer_paper"] for e in rows]
        ),
        "median_reach_chamfer_paper": _median([e["reach_chamfer_paper"] for e in rows]),
        "unreachable_goals": sum(e["reach_chamfer_paper"] >= tolerance for e in rows),
    }


def _span(bounds: list) -> str:
    lo, hi = bounds
    return f"{lo:g}+" if hi is None else f"{lo:g}-{hi:g}"


def format_error_sources(summary: dict[str, Any]) -> str:
    """The summary as a few printed lines."""
    n, m = summary["episodes"], summary["misses"]
    causes = ", ".join(f"{c} {k}" for c, k in summary["miss_causes"].items())
    lines = [
        f"error sources at {summary['tolerance_chamfer_paper']:g}: {m}/{n} missed ({causes})",
        f"  sensing floor median {summary['median_sensing_floor_chamfer_paper']:.4f}, straight "
        f"move to the goal's tool position median {summary['median_reach_chamfer_paper']:.4f} "
        f"({summary['unreachable_goals']} goals not reached by it)",
        "  model error by distance to go (mm): "
        + "; ".join(
            f"{_span(b['to_go_mm'])}: {b['median_error_mm']:.1f} ({b['observations']})"
            for b in summary["model_error_by_distance"]
            if b["observations"]
        ),
    ]
    return "\n".join(lines)
