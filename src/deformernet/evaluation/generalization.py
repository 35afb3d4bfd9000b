"""`deformernet evaluate generalization`: servo to unseen goals, inside and outside the training
distribution, with the paper's protocol (docs/design.md 3 and 6); writes results, a box plot and a
success-rate curve.

Success at a tolerance t is final chamfer_paper < t (the loop's own test), over the episodes
whose goal starts at or above t; goals that start below t are counted apart (`start_below`),
never as successes. A rate at a t below the loop's tolerance (`--servo.success-chamfer-paper`)
is flagged: the loop stopped as soon as it got below its own tolerance (docs/servoing.md).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from deformernet.config import atomic_write_text, command_line, save_resolved_config, write_csv
from deformernet.control.config import GraspArgs, GraspChoice
from deformernet.control.servo import ServoConfig, ShapeServo
from deformernet.evaluation.episodes import goal_episodes, regrasp_elsewhere
from deformernet.evaluation.plots import box_plot, success_curve
from deformernet.evaluation.view import ViewOptions, check_view_options, make_viewer
from deformernet.geometry.validation import check_output_dir
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.objects import ObjectArgs, ObjectOptions, check_shape, check_stiffness_class
from deformernet.sim.world import SimWorld, WorldConfig

SCALES = {"default": (2, 2, 2), "paper": (10, 10, 10)}
"""(inside objects, outside objects, goals per object)."""

MP_NOTE = "oracle: the manipulation point that generated the goal"

TOLERANCES = (0.1, 0.15, 0.2)
"""chamfer_paper tolerances the summary reports success at."""

EPISODE_FIELDS = (
    "object_type",
    "shape",
    "stiffness_kpa",
    "inside",
    "object_index",
    "goal_index",
    "initial_chamfer_paper",
    "final_chamfer_paper",
    "initial_chamfer_mm",
    "final_chamfer_mm",
    "steps",
    "seconds",
    "stop_reason",
    "start_below_tol",
    "success",
    "mp_method",
    "grasp_attempts",
    "first_final_chamfer_paper",
    "object",
)


@dataclass
class GeneralizationConfig(ViewOptions):
    """Evaluate a checkpoint on goals it has never seen, inside and outside its training range."""

    shape: tuple[str, ...] = ("box",)
    """One or more of box, cylinder, hemisphere (each object type evaluated with its own model)."""
    stiffness: tuple[int, ...] = (5,)
    """One or more stiffness classes (kPa: 1, 5, 10); object types are shape x stiffness."""
    checkpoint: tuple[Path, ...] = ()
    """One model folder for every type (e.g. a generalist), or one per object type in
    shape-major order (box 1, box 5, ..., cylinder 1, ...); `shipped:<name>` names a shipped
    model (`shipped:box_5kpa`); empty: --models-dir, else the shipped generalist, else the
    type's shipped model."""
    models_dir: Path | None = None
    """Folder holding one `<shape>_<k>kpa` model or run folder per object type (types missing
    there use the shipped model)."""
    out: Path = Path("eval_generalization")
    scale: Literal["default", "paper"] = "default"
    """default: 2 inside + 2 outside objects x 2 goals; paper: 10 + 10 x 10."""
    objects_inside: int | None = None
    objects_outside: int | None = None
    goals_per_object: int | None = None
    seed: int = 424242
    """Goal seed; the training data used other seeds (0 and 1 in the documented runs)."""
    target_vertices: int = 500
    obj: ObjectArgs = field(default_factory=ObjectOptions)
    """`--object ellipsoid` (or a mesh file ...) servoes that object with the `--shape` model."""
    grasp: GraspArgs = field(default_factory=GraspChoice)
    """Where the tool grasps (`--mp-method`, default auto: never the oracle) and its models."""
    regrasps: int = 1
    """After a miss (the loop stopped at or above its tolerance), let go and grasp the method's
    next-best point at least --regrasp-radius-mm from those tried, up to this many times; the
    episode's result is its last attempt. Only the methods that rank points (predictor, random)
    re-grasp; the others have one point. 0: one grasp per goal (the paper's protocol). Every
    row records its attempts and the first grasp's result."""
    regrasp_radius_mm: float = 25.0
    """No re-grasp lands within this distance of a point tried before (2.5 times the width
    of the predictor's training target, sigma 10 mm)."""
    tolerances: tuple[float, ...] = TOLERANCES
    """chamfer_paper tolerances the summary reports success at (from each final chamfer)."""
    servo: ServoConfig = field(default_factory=ServoConfig)
    """`--servo.success-chamfer-paper` is the loop's own tolerance (it stops below it); run it
    at 0.1 for a meaningful success rate at 0.1."""
    world: WorldConfig = field(default_factory=WorldConfig)
    progress: bool = True


def check_tolerances(tolerances: tuple[float, ...], loop: float) -> tuple[float, ...]:
    """Positive finite tolerances, each given once, in increasing order; the loop's too."""
    if not (isinstance(loop, (int, float)) and np.isfinite(loop) and loop > 0):
        raise ValueError(f"servo.success_chamfer_paper: must be a positive number, got {loop!r}")
    t = tuple(float(v) for v in tolerances)
    if not t or not all(np.isfinite(v) and v > 0 for v in t) or len(set(t)) != len(t):
        raise ValueError(f"tolerances: need distinct positive chamfer_paper values, got {t}")
    return tuple(sorted(t))


def _counts(cfg: GeneralizationConfig) -> tuple[int, int, int]:
    i, o, g = SCALES[cfg.scale]
    i = i if cfg.objects_inside is None else cfg.objects_inside
    o = o if cfg.objects_outside is None else cfg.objects_outside
    g = g if cfg.goals_per_object is None else cfg.goals_per_object
    if min(i, o, g) < 0 or i + o == 0 or g == 0:
        raise ValueError(
            f"need at least one object and one goal, got inside={i} outside={o} goals={g}"
        )
    return i, o, g


def _type_name(shape: str, stiffness: int) -> str:
    return f"{shape}_{int(stiffness)}kpa"


def _checkpoints(cfg: GeneralizationConfig, types: list[tuple[str, int]]) -> dict[str, Path]:
    """Model folder per object type: --checkpoint (one for every type, or one per type in
    order), else --models-dir, else shipped (the generalist when it ships)."""
    from deformernet.models.checkpoint import resolve_run_dir
    from deformernet.models.zoo import resolve_checkpoint

    if cfg.checkpoint and len(cfg.checkpoint) not in (1, len(types)):
        raise ValueError(
            f"checkpoint: give one for every type or one per object type ({len(types)}: "
            f"{', '.join(_type_name(*t) for t in types)}), got {len(cfg.checkpoint)}"
        )
    if cfg.models_dir is not None and not Path(cfg.models_dir).is_dir():
        raise FileNotFoundError(f"--models-dir {cfg.models_dir}: no such folder")
    paths = {}
    for i, (s, k) in enumerate(types):
        given = cfg.checkpoint[i if len(cfg.checkpoint) > 1 else 0] if cfg.checkpoint else None
        if given is None and cfg.models_dir is not None:
            candidate = Path(cfg.models_dir) / _type_name(s, k)
            given = candidate if candidate.exists() else None
        paths[_type_name(s, k)] = resolve_run_dir(resolve_checkpoint(given, s, k))
    return paths


def run_generalization(
    cfg: GeneralizationConfig, policies: dict[str, object] | None = None
) -> dict:
    """Run the evaluation; `policies` (shape -> policy) overrides the checkpoints (tests use it)."""
    for s in cfg.shape:
        check_shape(s)
    for k in cfg.stiffness:
        check_stiffness_class(k)
    cfg.obj.validate()
    loop_tol = float(cfg.servo.success_chamfer_paper)
    tolerances = check_tolerances(cfg.tolerances, loop_tol)
    check_regrasp(cfg.regrasps, cfg.regrasp_radius_mm)
    types = [(s, k) for s in cfg.shape for k in cfg.stiffness]
    n_in, n_out, n_goals = _counts(cfg)
    check_output_dir(cfg.out)
    check_view_options(cfg)
    if policies is None:
        from deformernet.models.policy import load_policy

        paths = _checkpoints(cfg, types)
        policies = {t: load_policy(p) for t, p in paths.items()}
        sources = {t: str(p) for t, p in paths.items()}
    else:  # injected (tests): keyed by object type or by shape
        policies = {_type_name(s, k): policies.get(_type_name(s, k), policies.get(s))
                    for s, k in types}  # fmt: skip
        sources = {t: "injected" for t in policies}
    cfg.out.mkdir(parents=True, exist_ok=True)
    save_resolved_config(cfg.out, cfg)
    selectors, mp_notes = {}, {}
    from deformernet.control.manipulation_point import resolve_grasp  # torch: lazy

    for s, k in types:
        selectors[_type_name(s, k)], _, mp_notes[_type_name(s, k)] = resolve_grasp(
            cfg.grasp, s, k, cfg.seed
        )
    world = SimWorld(cfg.world)
    viewer = make_viewer(cfg, "generalization")
    episodes: list[dict] = []
    total = len(types) * (n_in + n_out) * n_goals
    bar = tqdm(total=total, desc="episodes", disable=not cfg.progress, unit="ep")
    t_all = time.perf_counter()
    for shape, stiffness in types:
        name = _type_name(shape, stiffness)
        servo = ShapeServo(
            policies[name], SimRobot(world), SimCamera(world), cfg.servo, observer=viewer
        )
        for inside, n_obj in ((True, n_in), (False, n_out)):
            for ep in goal_episodes(
                world,
                shape,
                stiffness,
                inside,
                n_obj,
                n_goals,
                cfg.seed,
                cfg.target_vertices,
                mp_selector=selectors[name],
                objects=cfg.obj,
            ):
                selector = selectors[name]
                rec = servo.run(ep.goal_cloud)
                below = bool(rec.chamfer_paper[0] < loop_tol)
                first, first_error, records = rec, ep.mp_error_mm, [rec]
                tried = [ep.grasp_point]
                while (
                    not rec.success
                    and not below
                    and len(records) <= cfg.regrasps
                    and getattr(selector, "ranks", False)
                    and regrasp_elsewhere(world, ep, selector, tried, cfg.regrasp_radius_mm / 1e3)
                ):
                    tried.append(ep.grasp_point)
                    rec = servo.run(ep.goal_cloud)
                    records.append(rec)
                row = {
                    "object_type": name,
                    "shape": shape,
                    "stiffness_kpa": stiffness,
                    "inside": inside,
                    "object_index": ep.object_index,
                    "goal_index": ep.goal_index,
                    **rec.summary(),
                    "initial_chamfer_paper": first.chamfer_paper[0],
                    "initial_chamfer_mm": first.chamfer_mm[0],
                    "steps": sum(r.steps for r in records),
                    "seconds": sum(r.seconds for r in records),
                    # a goal that starts below the loop's tolerance is no success of the loop
                    "start_below_tol": below,
                    "success": bool(rec.success and not below),
                    "young_pa": ep.params.young,
                    "dims": ep.params.dims,
                    "manipulation_point": ep.manipulation_point.tolist(),
                    "mp_method": ep.mp_method,
                    "grasp_point": ep.grasp_point.tolist(),
                    "mp_error_mm": ep.mp_error_mm,
                    "grasp_attempts": len(records),
                    "grasp_points": [p.tolist() for p in tried],
                    "first_final_chamfer_paper": first.chamfer_paper[-1],
                    "first_stop_reason": first.stop_reason,
                    "first_mp_error_mm": first_error,
                    "timings_s": {
                        k: sum(r.timings.get(k, 0.0) for r in records) for k in rec.timings
                    },
                    "object": ep.params.label,
                }
                episodes.append(row)
                bar.update(1)
                bar.set_postfix(final_mm=f"{row['final_chamfer_mm']:.1f}")
    bar.close()
    world.close()
    if viewer is not None:
        viewer.close()
    results = {
        "command": command_line("evaluate generalization", None),
        "metric_note": "chamfer_paper: goal->current norm on 1024 FPS points (m); chamfer_mm: "
        "symmetric mean, mm",
        "manipulation_point": "; ".join(
            note if len(types) == 1 else f"{t}: {note}" for t, note in mp_notes.items()
        ),
        "checkpoints": sources,
        "regrasps": cfg.regrasps,
        "regrasp_radius_mm": cfg.regrasp_radius_mm,
        "regrasp_note": "after a miss, a method that ranks points (predictor, random) grasps its "
        "next-best point at least regrasp_radius_mm from those tried, up to regrasps times; the "
        "row's result is its last attempt (first_final_chamfer_paper: the first grasp's)",
        "seed": cfg.seed,
        "success_chamfer_paper": loop_tol,
        "loop_tolerance_chamfer_paper": loop_tol,
        "tolerances": list(tolerances),
        "tolerance_note": tolerance_note(loop_tol, tolerances),
        "summary": summarize(episodes, loop_tol, tolerances),
        "episodes": episodes,
        "wall_seconds": time.perf_counter() - t_all,
    }
    write_results(cfg.out, results)
    return results


def check_regrasp(regrasps: int, radius_mm: float) -> None:
    """Re-grasp count and radius, each failing with one line naming its option."""
    if isinstance(regrasps, bool) or not isinstance(regrasps, int) or regrasps < 0:
        raise ValueError(f"regrasps: must be a whole number >= 0, got {regrasps!r}")
    if not (isinstance(radius_mm, (int, float)) and np.isfinite(radius_mm) and radius_mm > 0):
        raise ValueError(f"regrasp_radius_mm: must be a positive number, got {radius_mm!r}")


def tolerance_note(loop_tol: float, tolerances: tuple[float, ...]) -> str:
    """What the success columns mean for this run (printed under the table, in results.json)."""
    note = (
        f"the loop ran to chamfer_paper < {loop_tol:g} (--servo.success-chamfer-paper); success "
        "at t = final chamfer_paper < t, over the goals that start at or above t (those below "
        "are counted apart as start_below)"
    )
    low = [f"{t:g}" for t in tolerances if t < loop_tol]
    if low:
        note += (
            f"; * at {', '.join(low)}: below the loop's tolerance, the loop stopped before "
            f"trying to reach it (rerun with --servo.success-chamfer-paper {min(tolerances):g})"
        )
    return note


def success_at(sel: list[dict], t: float, loop_tol: float) -> dict:
    """Success at tolerance t over the episodes whose goal starts at or above t."""
    evaluated = [e for e in sel if e["initial_chamfer_paper"] >= t]
    wins = sum(1 for e in evaluated if e["final_chamfer_paper"] < t)
    return {
        "success_rate": wins / len(evaluated) if evaluated else None,
        "successes": wins,
        "evaluated": len(evaluated),
        "start_below": len(sel) - len(evaluated),
        "loop_ran_to_it": bool(loop_tol <= t),
    }


def summarize(
    episodes: list[dict], loop_tol: float = 0.2, tolerances: tuple[float, ...] = TOLERANCES
) -> dict:
    """Per object type and inside/outside: medians, success at each tolerance (goals that
    start below it left out and counted), steps and time."""
    out: dict[str, dict] = {}
    for ot in dict.fromkeys(e["object_type"] for e in episodes):  # in evaluation order
        for inside in (True, False):
            sel = [e for e in episodes if e["object_type"] == ot and e["inside"] == inside]
            if not sel:
                continue
            obj = sel[0].get("object", sel[0]["shape"])
            label = ot if obj == sel[0]["shape"] else f"{ot} on {obj}"
            key = f"{label}/{'inside' if inside else 'outside'}"

            def med(k: str, sel: list[dict] = sel) -> float:
                return float(np.median([e[k] for e in sel]))

            by_tol = {f"{t:g}": success_at(sel, t, loop_tol) for t in tolerances}
            loop = success_at(sel, loop_tol, loop_tol)
            # the same goals had the first grasp been the only one (rows without re-grasps
            # or written before them: their final result)
            firsts = [
                {**e, "final_chamfer_paper": e.get("first_final_chamfer_paper",
                                                   e["final_chamfer_paper"])}
                for e in sel
            ]  # fmt: skip
            out[key] = {
                "episodes": len(sel),
                "start_below_tol": loop["start_below"],
                "loop_tolerance_chamfer_paper": loop_tol,
                "median_initial_chamfer_paper": med("initial_chamfer_paper"),
                "median_final_chamfer_paper": med("final_chamfer_paper"),
                "median_initial_chamfer_mm": med("initial_chamfer_mm"),
                "median_final_chamfer_mm": med("final_chamfer_mm"),
                "success": by_tol,
                "success_rate_loop_tolerance": loop["success_rate"],
                "success_first_grasp": {
                    f"{t:g}": success_at(firsts, t, loop_tol)
                    for t in sorted({*tolerances, loop_tol})
                },  # fmt: skip
                "regrasped": sum(1 for e in sel if e.get("grasp_attempts", 1) > 1),
                "mp_methods": sorted({str(e.get("mp_method")) for e in sel}),
                "mean_steps": float(np.mean([e["steps"] for e in sel])),
                "mean_seconds": float(np.mean([e["seconds"] for e in sel])),
            }
    return out


def write_results(out: Path, results: dict) -> None:
    episodes = results["episodes"]
    atomic_write_text(out / "results.json", json.dumps(results, indent=2) + "\n")
    write_csv(out / "results.csv", episodes, EPISODE_FIELDS)
    groups = {}
    for e in episodes:
        name = f"{e['object_type']}\n{'inside' if e['inside'] else 'outside'}"
        groups.setdefault(name, []).append(e["final_chamfer_mm"])
    box_plot(
        groups,
        "final chamfer_mm (symmetric, 1024 pts)",
        "Final Chamfer after servoing",
        out / "final_chamfer_boxplot.png",
    )
    curves: dict[str, list[float]] = {}
    starts: dict[str, list[float]] = {}
    for e in episodes:
        name = f"{e['object_type']} {'inside' if e['inside'] else 'outside'}"
        curves.setdefault(name, []).append(e["final_chamfer_paper"])
        starts.setdefault(name, []).append(e["initial_chamfer_paper"])
    loop_tol = results.get("loop_tolerance_chamfer_paper", results.get("success_chamfer_paper"))
    success_curve(
        curves,
        np.round(np.arange(0.05, 0.4001, 0.025), 3),
        "tolerance t on final chamfer_paper (goal->current, 1024 pts)",
        "Success rate vs tolerance (goals starting below t left out)",
        out / "success_vs_tolerance.png",
        initials=starts,
        loop_tolerance=loop_tol,
        marks=results.get("tolerances"),
    )


def _cell(v: dict | None) -> str:
    if v is None or v["success_rate"] is None:
        return f"{'-':>13s}"
    mark = "" if v["loop_ran_to_it"] else "*"
    frac = f"{v['successes']}/{v['evaluated']}"
    return f"{frac:>7s} {v['success_rate']:4.0%}{mark:1s}"


def format_table(summary: dict, tolerances: tuple[float, ...] | list[float]) -> str:
    """The summary as a text table: one row per object type x inside/outside."""
    tols = [f"{t:g}" for t in tolerances]
    head = (
        f"{'group':30s} {'n':>3s} {'start<tol':>9s}  {'chamfer_mm median':>17s}  "
        f"{'chamfer_paper median':>20s}  "
        + "  ".join(f"{'@' + t:>12s} " for t in tols)
        + f"  {'1st grasp @tol':>14s} {'steps':>5s} {'s/ep':>5s}  mp"
    )
    lines = [head]
    for key, v in summary.items():
        below = "/".join(str(v["success"][t]["start_below"]) for t in tols)
        loop = f"{v['loop_tolerance_chamfer_paper']:g}"
        firsts = v.get("success_first_grasp", v["success"]).get(loop)
        lines.append(
            f"{key:30s} {v['episodes']:3d} {below:>9s}  "
            f"{v['median_initial_chamfer_mm']:7.2f} -> {v['median_final_chamfer_mm']:6.2f}  "
            f"{v['median_initial_chamfer_paper']:9.3f} -> {v['median_final_chamfer_paper']:7.3f}  "
            + "  ".join(_cell(v["success"][t]) for t in tols)
            + f"  {_cell(firsts):>14s}"
            + f" {v['mean_steps']:5.1f} {v['mean_seconds']:5.1f}  {','.join(v['mp_methods'])}"
        )
    lines.append(
        f"start<tol: goals starting below {' / '.join(tols)} (left out of that column's rate); "
        "@t: successes/evaluated rate; 1st grasp: at the loop's tolerance, had no goal been "
        "re-grasped after a miss"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    import tyro

    cfg = tyro.cli(GeneralizationConfig, args=argv, description=GeneralizationConfig.__doc__)
    res = run_generalization(cfg)
    print(f"manipulation point: {res['manipulation_point']}")
    print(format_table(res["summary"], res["tolerances"]))
    print(res["tolerance_note"])
    print(
        f"wrote {cfg.out}/results.json, results.csv, final_chamfer_boxplot.png, "
        "success_vs_tolerance.png"
    )
