"""`deformernet evaluate baselines`: DeformerNet, RRT, PPO+HER and the FPFH model on the same goals.

The paper's comparison (docs/design.md 6): one box, one manipulation point (`baselines.task`), goals
from a held-out seed. DeformerNet, PPO and the FPFH model run in the same closed servo loop
(`control.servo.ShapeServo`, its stop rules); RRT plans with the simulator as its forward model
and is scored on the shape at the end of its returned path. For every method: the success rate
against a range of tolerances on the final chamfer_paper (one figure) and the compute time per
goal: the time spent in the policy for the learned methods (goal and current encoding or
descriptors, network; not the robot's motion or sensing), and for RRT its planning time
(simulation included: it is the planner's model).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, TypedDict

import numpy as np

from deformernet.baselines.config import BaselineTask
from deformernet.baselines.fpfh import FpfhModel
from deformernet.baselines.rl import ActorCritic
from deformernet.baselines.rrt import JointSpaceRRT, RRTConfig
from deformernet.baselines.task import make_goal, setup_task
from deformernet.config import (
    COUNT,
    OUT_DIR,
    SEED,
    THREADS,
    Range,
    Scale,
    atomic_write_text,
    check_output_dir,
    scale_preset,
    to_dict,
    write_csv,
)
from deformernet.control.servo import ServoConfig, ShapeServo
from deformernet.evaluation.episodes import GoalEpisode
from deformernet.evaluation.plots import success_curve
from deformernet.evaluation.runner import EvaluationRun, write_results_json
from deformernet.geometry import chamfer_mm
from deformernet.models.checkpoint import resolve_pretrained
from deformernet.models.policy import make_policy
from deformernet.models.zoo import resolve_checkpoint, shipped_checkpoint
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.world import SimWorld, WorldConfig

METHODS = ("deformernet", "rrt", "rl", "fpfh")
Method = Literal["deformernet", "rrt", "rl", "fpfh"]
BaselinesScale = Literal["quick", Scale]
"""The scales plus `quick`, the first look a run without --scale takes."""


class RRTPreset(TypedDict):
    """A scale's goals and RRT's caps per goal (None: the rrt options as given)."""

    goals: int
    rrt_max_samples: int | None
    rrt_time_budget_s: float | None


SCALES: dict[BaselinesScale, RRTPreset] = {
    "quick": {"goals": 2, "rrt_max_samples": 50, "rrt_time_budget_s": 20.0},
    "default": {"goals": 3, "rrt_max_samples": 200, "rrt_time_budget_s": 120.0},
    "paper": {"goals": 10, "rrt_max_samples": None, "rrt_time_budget_s": None},
}
"""quick and default cap RRT per goal (the paper's ran 3-122 min per goal); paper uses --rrt.*
as given. quick is what a run without --scale uses: about a minute, a first look."""
DEFAULT_TOLERANCES = tuple(round(0.05 * k, 2) for k in range(1, 21))


@dataclass
class BaselinesConfig:
    """Compare DeformerNet with RRT, PPO+HER and Hu et al.'s FPFH model on one box and grasp."""

    out: Annotated[Path, OUT_DIR] = Path("eval_baselines")
    methods: tuple[Method, ...] | None = None
    """methods to compare; default: all four (the shipped models, or the checkpoints given);
    a learned method with no model for the task's object type is named and left out"""
    checkpoint: Path | None = None
    """DeformerNet model folder; None uses the shipped model for the task's shape/stiffness"""
    fpfh_checkpoint: Path | None = None
    """run folder (or its best/) of `deformernet train-fpfh`; None uses the FPFH model shipped
    for the task's object type (box 5 kPa)"""
    rl_checkpoint: Path | None = None
    """run folder (or its last/) of `deformernet train-rl`; None uses the PPO + HER agent
    shipped for the task's object type (box 5 kPa)"""
    scale: BaselinesScale = "quick"
    """quick: 2 goals, RRT capped at 50 samples and 20 s per goal (about a minute); default: 3
    goals, RRT capped at 200 samples and 120 s per goal (the results in docs/baselines.md, minutes);
    paper: 10 goals and the RRT budget of the rrt options (10,000 samples, no time limit)"""
    goals: Annotated[int | None, COUNT] = None
    """number of goals (overrides the scale)"""
    seed: Annotated[int, SEED] = 424242
    """goal seed, held out from DeformerNet's data (seeds 0, 1) and PPO's training goals"""
    task: BaselineTask = field(default_factory=BaselineTask)
    rrt: RRTConfig = field(default_factory=RRTConfig)
    servo: ServoConfig = field(default_factory=lambda: ServoConfig(success_chamfer_paper=0.1))
    """the closed loop of the learned methods; it stops at RRT's goal tolerance (0.1, the
    original's), so every method aims at the same target"""
    world: WorldConfig = field(default_factory=WorldConfig)
    tolerances: Annotated[tuple[float, ...], Range(gt=0, le=10)] = DEFAULT_TOLERANCES
    """chamfer_paper tolerances of the success-rate curve"""
    threads: Annotated[int, THREADS] = 1
    """torch CPU threads for the networks (compute times are reported for this many)"""
    progress: bool = True


_TRAIN_HINT = {
    "fpfh": "deformernet train-fpfh --data DATA --out RUN",
    "rl": "deformernet train-rl --out RUN",
}


BASELINE_MODELS = {"rl": ActorCritic, "fpfh": FpfhModel}
"""Each learned baseline's model type; its `shipped` names the assets folder of its models."""


def _baseline_checkpoint(cfg: BaselinesConfig, method: str) -> Path | None:
    """The folder a learned baseline loads: its --*-checkpoint, else the model shipped for the
    task's object type (None when neither exists)."""
    run = {"fpfh": cfg.fpfh_checkpoint, "rl": cfg.rl_checkpoint}[method]
    if run is not None:
        return resolve_pretrained(run)
    kind = BASELINE_MODELS[method].shipped
    return None if kind is None else shipped_checkpoint(cfg.task.shape, cfg.task.stiffness, kind)


def unavailable_methods(cfg: BaselinesConfig, given: dict[str, object]) -> dict[str, str]:
    """Learned methods with no model given, shipped or injected: method -> how to add one."""
    out: dict[str, str] = {}
    task = cfg.task
    if (
        "deformernet" not in given
        and cfg.checkpoint is None
        and shipped_checkpoint(task.shape, task.stiffness) is None
    ):
        out["deformernet"] = (
            f"no model ships for {task.shape} {task.stiffness} kPa: pass --checkpoint RUN "
            "(from `deformernet train`)"
        )
    for m in ("rl", "fpfh"):
        if m not in given and _baseline_checkpoint(cfg, m) is None:
            out[m] = (
                f"no {m} model ships for {task.shape} {task.stiffness} kPa: pass "
                f"--{m}-checkpoint RUN (train one with `{_TRAIN_HINT[m]}`)"
            )
    return out


def chosen_methods(
    cfg: BaselinesConfig, given: dict[str, object]
) -> tuple[tuple[str, ...], dict[str, str]]:
    """(methods to run, methods left out -> how to add them): --methods, else all available."""
    if cfg.methods is not None:
        return tuple(dict.fromkeys(cfg.methods)), {}
    left_out = unavailable_methods(cfg, given)
    return tuple(m for m in METHODS if m not in left_out), left_out


def load_policies(
    cfg: BaselinesConfig, given: dict[str, object], methods: tuple[str, ...] | None = None
) -> dict[str, tuple[Any, str]]:
    """(policy, source) of every learned method asked for; all load before any episode runs."""
    out: dict[str, tuple[Any, str]] = {}
    for m in chosen_methods(cfg, given)[0] if methods is None else methods:
        if m == "rrt":
            continue
        if m in given:
            out[m] = (given[m], "injected")
            continue
        if m == "deformernet":
            path = resolve_checkpoint(cfg.checkpoint, cfg.task.shape, cfg.task.stiffness)
        else:
            found = _baseline_checkpoint(cfg, m)
            if found is None:
                raise FileNotFoundError(
                    f"{m}: no model ships for {cfg.task.shape} {cfg.task.stiffness} kPa; pass "
                    f"--{m}-checkpoint RUN (train one with `{_TRAIN_HINT[m]}`) or leave {m} "
                    "out of --methods"
                )
            path = found
        out[m] = (make_policy(m, path), str(path))
    return out


def task_episodes(
    world: SimWorld, task: BaselineTask, n_goals: int, goal_seed: int
) -> list[GoalEpisode]:
    """The evaluation goals (same for every method); the world is left at the start state."""
    ts = setup_task(world, task)
    episodes = []
    for g in range(int(n_goals)):
        rng = np.random.default_rng(np.random.SeedSequence(int(goal_seed), spawn_key=(g,)))
        goal = make_goal(world, ts, rng)
        episodes.append(
            GoalEpisode(
                0,
                g,
                ts.params,
                ts.manipulation_point.copy(),
                goal.cloud,
                goal.tool_position,
                ts.start_state,
            )
        )
    return episodes


def _stats(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return {"mean": float("nan"), "min": float("nan"), "max": float("nan"), "std": 0.0}
    return {
        "mean": float(v.mean()),
        "min": float(v.min()),
        "max": float(v.max()),
        "std": float(v.std()),
    }


def summarize(rows: list[dict], methods: tuple[str, ...], tolerances: tuple[float, ...]) -> dict:
    out = {}
    for m in methods:
        sel = [r for r in rows if r["method"] == m]
        finals = np.array([r["final_chamfer_paper"] for r in sel])
        out[m] = {
            "success_by_tolerance": {
                f"{t:g}": float((finals <= t).mean()) if len(finals) else float("nan")
                for t in tolerances
            },
            "compute_s": _stats([r["compute_s"] for r in sel]),
            "episodes": len(sel),
            "median_final_chamfer_paper": float(np.median(finals)) if len(sel) else float("nan"),
            "median_final_chamfer_mm": float(np.median([r["final_chamfer_mm"] for r in sel]))
            if sel
            else float("nan"),
            "wall_s": _stats([r["wall_s"] for r in sel]),
        }
    return out


def run_baselines(cfg: BaselinesConfig, policies: dict[str, object] | None = None) -> dict:
    """Run every method on the same goals; `policies` (method -> policy) replaces loading."""
    methods, left_out = chosen_methods(cfg, policies or {})
    if not methods:
        raise ValueError("methods: choose at least one of " + ", ".join(METHODS))
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; choose from {list(METHODS)}")
    preset = scale_preset(SCALES, cfg.scale)
    n_goals = preset["goals"] if cfg.goals is None else int(cfg.goals)
    if n_goals < 1:
        raise ValueError(f"goals: need at least 1, got {n_goals}")
    rrt_cfg = dataclasses.replace(cfg.rrt)
    if preset["rrt_max_samples"] is not None:
        rrt_cfg.max_samples = min(rrt_cfg.max_samples, preset["rrt_max_samples"])
    if preset["rrt_time_budget_s"] is not None:
        cap = preset["rrt_time_budget_s"]
        rrt_cfg.time_budget_s = (
            cap if rrt_cfg.time_budget_s is None else min(rrt_cfg.time_budget_s, cap)
        )
    import torch

    torch.set_num_threads(max(1, int(cfg.threads)))
    check_output_dir(cfg.out)
    loaded = load_policies(cfg, policies or {}, methods)
    plan = [f"{m}-{g}" for m in methods for g in range(n_goals)]
    with EvaluationRun(
        "evaluate baselines", cfg, cfg.out, plan, progress=cfg.progress, ignored=("threads",)
    ) as run:
        world = run.closing(SimWorld(cfg.world))
        episodes = task_episodes(world, cfg.task, n_goals, cfg.seed)
        for m in methods:
            for ep in episodes:
                key = f"{m}-{ep.goal_index}"
                if run.done(key):
                    continue
                world.set_state(ep.start_state)
                t0 = time.perf_counter()
                if m == "rrt":
                    res = JointSpaceRRT(world, rrt_cfg).plan(ep.goal_cloud, ep.start_state)
                    row = {
                        **res.summary(),
                        "compute_s": res.planning_s,
                        "final_chamfer_mm": chamfer_mm(ep.goal_cloud, res.final_cloud),
                        "steps": len(res.path_q) - 1,
                        "success": res.success,
                    }
                else:
                    servo = ShapeServo(loaded[m][0], SimRobot(world), SimCamera(world), cfg.servo)
                    rec = servo.run(ep.goal_cloud)
                    row = {
                        **rec.summary(),
                        "compute_s": rec.timings["policy_s"],
                        "timings_s": rec.timings,
                    }
                row.update(method=m, goal_index=ep.goal_index, wall_s=time.perf_counter() - t0)
                run.add(key, row, method=m, final=f"{row['final_chamfer_paper']:.3f}")
                run.note(
                    f"{m:12s} goal {ep.goal_index:3d}  chamfer_paper "
                    f"{row['initial_chamfer_paper']:.3f} -> {row['final_chamfer_paper']:.3f}  "
                    f"compute {row['compute_s']:.2f} s  ({row['stop_reason']})"
                )
    rows = run.rows
    results = run.results(
        {
            "methods": summarize(rows, methods, tuple(cfg.tolerances)),
            "tolerances": [float(t) for t in cfg.tolerances],
            "metric": "chamfer_paper",
            "metric_note": "final chamfer_paper(goal, final cloud): goal->current "
            "nearest-neighbour norm on 1024 FPS points (m); success at a tolerance = final <= "
            "tolerance",
            "compute_note": "learned methods: time in the policy (goal encoding + every step's "
            "prediction); "
            "rrt: planning time including its simulator calls",
            "setting": {
                "task": to_dict(cfg.task),
                "manipulation_point": episodes[0].manipulation_point.tolist(),
                "object": episodes[0].params.to_dict(),
                "goal_seed": cfg.seed,
                "goals": n_goals,
                "scale": cfg.scale,
                "rrt": to_dict(rrt_cfg),
                "servo_success_chamfer_paper": cfg.servo.success_chamfer_paper,
                "torch_threads": int(cfg.threads),
            },
            "methods_left_out": left_out,
            "sources": {m: s for m, (_, s) in loaded.items()}
            | ({"rrt": "planner"} if "rrt" in methods else {}),
        }
    )
    write_outputs(cfg.out, results)
    return results


REPORT_TOLERANCES = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0)
"""The columns of the success table (those among the run's tolerances): the paper's figure
read at the tolerances people quote."""


def success_table(results: dict) -> str:
    """Success per method at the report tolerances, median final chamfer_paper and mean
    compute per goal, as Markdown (the figure's numbers)."""
    cols = [t for t in REPORT_TOLERANCES if any(abs(t - x) < 1e-9 for x in results["tolerances"])]
    head = " | ".join(f"{t:g}" for t in cols)
    lines = [
        f"| method | goals | success at chamfer_paper {head} | median final "
        "| compute per goal (s) |",
        "|---|---|" + "---|" * len(cols) + "---|---|",
    ]
    for m, v in results["methods"].items():
        rates = " | ".join(f"{100 * v['success_by_tolerance'][f'{t:g}']:.0f} %" for t in cols)
        lines.append(
            f"| {m} | {v['episodes']} | {rates} | {v['median_final_chamfer_paper']:.3f} "
            f"| {v['compute_s']['mean']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def compute_table(results: dict) -> str:
    """The compute-time table (seconds per goal) as Markdown."""
    lines = [
        "| method | goals | mean (s) | min (s) | max (s) | std (s) |",
        "|---|---|---|---|---|---|",
    ]
    for m, v in results["methods"].items():
        c = v["compute_s"]
        lines.append(
            f"| {m} | {v['episodes']} | {c['mean']:.3f} | {c['min']:.3f} | {c['max']:.3f} "
            f"| {c['std']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, results: dict) -> None:
    write_results_json(out, results)
    atomic_write_text(out / "compute_time.md", compute_table(results))
    atomic_write_text(out / "success.md", success_table(results))
    fields = (
        "method",
        "goal_index",
        "initial_chamfer_paper",
        "final_chamfer_paper",
        "final_chamfer_mm",
        "success",
        "compute_s",
        "wall_s",
        "steps",
        "stop_reason",
    )
    write_csv(out / "results.csv", results["episodes"], fields)
    curves: dict[str, list[float]] = {}
    for r in results["episodes"]:
        curves.setdefault(r["method"], []).append(r["final_chamfer_paper"])
    success_curve(
        curves,
        np.asarray(results["tolerances"]),
        "tolerance on final chamfer_paper (goal->current, 1024 pts)",
        "Baselines: success rate vs tolerance (one box, one grasp)",
        out / "success_vs_tolerance.png",
    )
