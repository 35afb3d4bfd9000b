"""`deformernet select-mp` and `deformernet evaluate mp`: choosing where to grasp.

    # where to grasp, from two cloud files (JSON on stdout, a PNG of the keypoints)
    deformernet select-mp --initial A.ply --goal B.ply --checkpoint KP_RUN --fixed-side ymin:25%
    # oracle vs keypoint vs regression vs random, servoing to the same goals
    deformernet evaluate mp --keypoint-checkpoint KP_RUN --mp-regressor REG_RUN --out eval_mp

`evaluate mp` builds goals exactly like `evaluate generalization` (an oracle grasp moved to a
random target), then for every goal and method: the method picks a point from the initial and
goal views only, the object is re-grasped there from its rest state, and the policy servos to
the goal. It reports, per method, the success rate (the loop's chamfer_paper < 0.2 rule), the
median final chamfer_mm and the median distance of the grasped point to the oracle's (mm).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from deformernet.config import (
    check_output_dir,
    scale_preset,
    write_csv,
)
from deformernet.control.manipulation_point import (
    METHODS,
    MPInputs,
    MPSelection,
    load_keypoint_selector,
    load_predictor_selector,
    load_regression_selector,
    resolve_grasp,
    shipped_keypoint_checkpoint,
    shipped_predictor_checkpoint,
    shipped_regressor_checkpoint,
)
from deformernet.control.servo import ShapeServo, ToolTargetOracle
from deformernet.evaluation.config import SCALES, MPEvalConfig, SelectMPConfig
from deformernet.evaluation.episodes import GoalEpisode, goal_episodes, grasp_from_rest
from deformernet.evaluation.plots import box_plot, pyplot, save_figure
from deformernet.evaluation.runner import EvaluationRun, load_servo_policy, write_results_json
from deformernet.geometry import chamfer_mm, chamfer_paper, resample_cloud
from deformernet.geometry.validation import check_object_cloud
from deformernet.models.grasp import candidates_from_cloud
from deformernet.models.keypoints import PinholeView
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.world import SimWorld

EPISODE_FIELDS = (
    "method",
    "object_index",
    "goal_index",
    "mp_error_mm",
    "raw_mp_error_mm",
    "initial_chamfer_mm",
    "final_chamfer_mm",
    "final_chamfer_paper",
    "success",
    "steps",
    "stop_reason",
    "select_seconds",
)


# -- evaluate mp ---------------------------------------------------------------------------------


class DisplacementOracle(ToolTargetOracle):
    """Scripted policy: drive the tool to `target`, set per episode to the chosen grasp point
    plus the goal's tool displacement (the servo loop's `ToolTargetOracle`)."""


def _median(values: list[float]) -> float | None:
    vals = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.median(vals)) if vals else None


def summarize_methods(rows: list[dict[str, Any]], methods: tuple[str, ...]) -> dict[str, Any]:
    """Per method: success rate, median final chamfer_mm, median grasp distance to the oracle."""
    out: dict[str, Any] = {}
    for m in methods:
        sel = [r for r in rows if r["method"] == m]
        out[m] = {
            "episodes": len(sel),
            "success_rate": float(np.mean([r["success"] for r in sel])) if sel else None,
            "median_final_chamfer_mm": _median([r["final_chamfer_mm"] for r in sel]),
            "median_initial_chamfer_mm": _median([r["initial_chamfer_mm"] for r in sel]),
            "median_mp_error_mm": _median([r["mp_error_mm"] for r in sel]),
            "mean_mp_error_mm": float(np.mean([r["mp_error_mm"] for r in sel])) if sel else None,
            "grasp_failures": sum(r["stop_reason"] == "grasp_failed" for r in sel),
            "median_select_ms": _median([1000 * r["select_seconds"] for r in sel]),
        }
    return out


def unavailable_methods(cfg: MPEvalConfig, selectors: dict[str, Any]) -> dict[str, str]:
    """Model-based methods with no model (given, shipped or injected): method -> how to add one."""
    shape, kpa = cfg.object.shape, cfg.object.stiffness
    kind, folder = f"{shape} {kpa} kPa", cfg.object.name
    g = cfg.grasp
    models = (  # method, given model, shipped model, what it is, training command, flag, assets/
        ("keypoint", g.keypoint_checkpoint, shipped_keypoint_checkpoint, "keypoint model",
         "train-keypoints", "--keypoint-checkpoint", "keypoints"),
        ("regression", g.mp_regressor, shipped_regressor_checkpoint, "regressor",
         "train-mp-regressor", "--mp-regressor", "mp_regressor"),
        ("predictor", g.mp_predictor, shipped_predictor_checkpoint, "dense predictor",
         "train-mp-predictor", "--mp-predictor", "mp_predictor"),
    )  # fmt: skip
    out: dict[str, str] = {}
    for method, given, shipped, what, train, flag, assets in models:
        if method in selectors or given is not None or shipped(shape, kpa):
            continue
        out[method] = (
            f"no {what} for {kind}: train one (`deformernet {train}`) and pass {flag} RUN, "
            f"or ship it as assets/{assets}/{folder}"
        )
    return out


def run_mp_evaluation(
    cfg: MPEvalConfig,
    policy: Any | None = None,
    selectors: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run the comparison; write results.json, results.csv and two box plots into cfg.out.

    `policy` overrides the checkpoint and `selectors` (method -> selector) the model options
    (tests use both).
    """
    cfg.object.validate()
    check_output_dir(cfg.out)
    selectors = dict(selectors or {})
    left_out: dict[str, str] = {}
    if cfg.methods is None:
        left_out = unavailable_methods(cfg, selectors)
        methods = tuple(m for m in METHODS if m not in left_out)
    else:
        methods = tuple(cfg.methods)
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods or len(set(methods)) != len(methods):
        raise ValueError(f"methods: {list(methods)}; choose distinct ones of {METHODS}")
    n_obj, n_goals = scale_preset(SCALES, cfg.scale)
    n_obj = n_obj if cfg.objects is None else cfg.objects
    n_goals = n_goals if cfg.goals_per_object is None else cfg.goals_per_object
    if n_obj < 1 or n_goals < 1:
        raise ValueError(f"need at least one object and one goal, got {n_obj} x {n_goals}")
    notes: dict[str, str] = {}
    for m in methods:
        if m == "oracle":
            notes[m] = "oracle: the manipulation point that generated the goal"
        elif m in selectors:
            notes[m] = f"{m}: injected selector"
        else:
            sel, _, notes[m] = resolve_grasp(
                cfg.grasp, cfg.object.shape, cfg.object.stiffness, cfg.seed, m
            )
            selectors[m] = sel
    if policy is not None:
        source = "injected"
    elif cfg.oracle_policy:
        source = "oracle policy: the goal's tool displacement from the chosen grasp"
    else:
        policy, source = load_servo_policy(cfg.checkpoint, cfg.object.shape, cfg.object.stiffness)
    plan = [_key(i, g, m) for i in range(n_obj) for g in range(n_goals) for m in methods]
    with EvaluationRun("evaluate mp", cfg, cfg.out, plan, progress=cfg.progress) as run:
        world = run.closing(SimWorld(cfg.world))
        robot, camera = SimRobot(world), SimCamera(world)
        if policy is None:  # --oracle-policy
            policy = DisplacementOracle(robot, cfg.oracle_max_step)
        oracle = policy if isinstance(policy, DisplacementOracle) else None
        if oracle is not None:
            oracle.robot = robot
        servo = ShapeServo(policy, robot, camera, cfg.servo)

        def done(i: int, g: int) -> bool:
            return all(run.done(_key(i, g, m)) for m in methods)

        for ep in goal_episodes(
            world,
            cfg.object.shape,
            cfg.object.stiffness,
            cfg.object.inside,
            n_obj,
            n_goals,
            cfg.seed,
            cfg.object.target_vertices,
            objects=cfg.object.obj,
            skip=done,
        ):
            for m in methods:
                key = _key(ep.object_index, ep.goal_index, m)
                if not run.done(key):
                    row = _method_row(
                        world, servo, oracle, selectors, ep, m, cfg.servo.cloud_points
                    )
                    run.add(key, row, method=m, final_mm=f"{row['final_chamfer_mm']:.1f}")
    rows = run.rows
    results = run.results(
        {
            "methods": summarize_methods(rows, methods),
            "method_notes": notes,
            "methods_left_out": left_out,
            "policy": source,
            "shape": cfg.object.shape,
            "stiffness_kpa": cfg.object.stiffness,
            "inside": cfg.object.inside,
            "seed": cfg.seed,
            "objects": n_obj,
            "goals_per_object": n_goals,
            "success": f"the servo loop's rule: chamfer_paper < {cfg.servo.success_chamfer_paper}",
            "metric_note": "chamfer_mm: symmetric mean, mm, 1024 FPS points; mp_error_mm: "
            "distance of the grasped point to the point that generated the goal",
        }
    )
    write_results_json(cfg.out, results)
    write_csv(cfg.out / "results.csv", rows, EPISODE_FIELDS)
    for key, label, name in (
        ("final_chamfer_mm", "final chamfer_mm (symmetric, 1024 pts)", "final_chamfer_by_method"),
        ("mp_error_mm", "grasp distance to the oracle point (mm)", "mp_error_by_method"),
    ):
        groups = {m: [r[key] for r in rows if r["method"] == m] for m in methods}
        box_plot(
            groups, label, f"{cfg.object.shape} {cfg.object.stiffness} kPa", cfg.out / f"{name}.png"
        )
    return results


def _key(object_index: int, goal_index: int, method: str) -> str:
    """The stored row's name: object, goal and grasp-choice method."""
    return f"{object_index}-{goal_index}-{method}"


def _method_row(
    world: SimWorld,
    servo: ShapeServo,
    oracle: DisplacementOracle | None,
    selectors: dict[str, Any],
    ep: GoalEpisode,
    m: str,
    cloud_points: int,
) -> dict[str, Any]:
    """One goal servoed from the grasp method `m` chooses (the oracle: the goal's own point);
    a choice with no reachable grasp near it is a failure without a servo run."""
    goal = resample_cloud(ep.goal_cloud, cloud_points)
    t = time.perf_counter()
    raw = ep.manipulation_point
    row: dict[str, Any] = {"method": m, "object_index": ep.object_index}
    row["goal_index"] = ep.goal_index
    try:
        if m == "oracle":
            grasp, start = ep.manipulation_point.copy(), ep.start_state
            select_s = 0.0
        else:
            selection: MPSelection = selectors[m].select(ep.mp_inputs())
            select_s = time.perf_counter() - t
            raw = selection.raw_point
            grasp, start = grasp_from_rest(world, ep, selection.point)
    except RuntimeError as exc:  # no reachable candidate near the chosen point
        world.set_state(ep.rest_state)
        rest = resample_cloud(ep.initial.cloud, cloud_points)
        cm = chamfer_mm(goal, rest)
        row.update(
            mp_error_mm=float(np.linalg.norm(raw - ep.manipulation_point) * 1000),
            raw_mp_error_mm=float(np.linalg.norm(raw - ep.manipulation_point) * 1000),
            initial_chamfer_mm=cm,
            final_chamfer_mm=cm,
            final_chamfer_paper=chamfer_paper(goal, rest),
            success=False,
            steps=0,
            stop_reason="grasp_failed",
            error=str(exc),
            select_seconds=time.perf_counter() - t,
        )
        return row
    world.set_state(start)
    if oracle is not None:
        oracle.target = grasp + (ep.goal_tool_position - ep.manipulation_point)
    summary = servo.run(ep.goal_cloud).summary()
    row.update(
        mp_error_mm=float(np.linalg.norm(grasp - ep.manipulation_point) * 1000),
        raw_mp_error_mm=float(np.linalg.norm(raw - ep.manipulation_point) * 1000),
        initial_chamfer_mm=summary["initial_chamfer_mm"],
        final_chamfer_mm=summary["final_chamfer_mm"],
        final_chamfer_paper=summary["final_chamfer_paper"],
        success=bool(summary["success"]),
        steps=summary["steps"],
        stop_reason=summary["stop_reason"],
        select_seconds=select_s,
        oracle_point=ep.manipulation_point.tolist(),
        grasp_point=grasp.tolist(),
    )
    return row


# -- select-mp -----------------------------------------------------------------------------------


def _read(path: Path, name: str, cfg: SelectMPConfig) -> np.ndarray:
    from deformernet.geometry.io import read_cloud

    try:
        points = read_cloud(path, topic=cfg.topic, index=cfg.index).points
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"{name}: {exc}") from exc
    return check_object_cloud(points, f"{name} ({path})")  # the check `predict`/`servo` apply


_SELECT_MP_MODELS = {
    "keypoint": (shipped_keypoint_checkpoint, "keypoint model", "train-keypoints"),
    "regression": (shipped_regressor_checkpoint, "regressor", "train-mp-regressor"),
    "predictor": (shipped_predictor_checkpoint, "dense predictor", "train-mp-predictor"),
}
"""select-mp's `--method` -> (the shipped-model lookup, what the model is called, its trainer)."""


def select_from_files(cfg: SelectMPConfig) -> tuple[MPSelection, MPInputs]:
    """Read the files, build the candidates, run the chosen selector."""
    initial = _read(cfg.initial, "initial", cfg)
    goal = _read(cfg.goal, "goal", cfg)
    candidates = candidates_from_cloud(initial, cfg.fixed_side)
    inputs = MPInputs(initial_cloud=initial, goal_cloud=goal, candidates=candidates)
    if cfg.exclude:
        values = np.asarray(cfg.exclude, dtype=np.float64)
        if values.size % 3 or not np.isfinite(values).all():
            raise ValueError(
                f"--exclude: needs finite x y z triples (metres), got {len(values)} values"
            )
        r = cfg.exclude_radius_mm
        if not (isinstance(r, (int, float)) and np.isfinite(r) and r > 0):
            raise ValueError(f"--exclude-radius-mm: must be a positive number, got {r!r}")
        inputs.exclude, inputs.exclude_radius = values.reshape(-1, 3), r / 1e3
    shape, kpa = cfg.object.shape, cfg.object.stiffness
    shipped, what, trainer = _SELECT_MP_MODELS[cfg.method]
    ckpt = cfg.checkpoint or shipped(shape, kpa)
    if ckpt is None:
        raise FileNotFoundError(
            f"--method {cfg.method}: no {what} ships for {shape} {kpa} kPa; train one with "
            f"`deformernet {trainer}` and pass --checkpoint RUN"
        )
    if cfg.method == "regression":
        return load_regression_selector(ckpt).select(inputs), inputs
    if cfg.method == "predictor":
        return load_predictor_selector(ckpt).select(inputs), inputs
    sel = load_keypoint_selector(ckpt, cfg.top_m)
    if cfg.camera_position or cfg.camera_target or cfg.camera_fovy:
        base = sel.view or PinholeView()
        sel.view = PinholeView(
            position=tuple(cfg.camera_position or base.position),
            target=tuple(cfg.camera_target or base.target),
            fovy=float(cfg.camera_fovy or base.fovy),
            width=base.width,
            height=base.height,
        )
    return sel.select(inputs), inputs


def plot_selection(path: Path, inputs: MPInputs, selection: MPSelection) -> Path:
    """Both clouds, the keypoints and their displacements (top M in black), the chosen point.

    Three panels: an oblique 3D view, the top view (x, y) and the side view (y, z).
    """
    plt = pyplot()
    a = np.asarray(inputs.initial_cloud)
    b = np.asarray(inputs.goal_cloud)
    d = selection.details
    has_kp = "keypoints_initial" in d
    if has_kp:
        ka, kb = np.asarray(d["keypoints_initial"]), np.asarray(d["keypoints_goal"])
        top = np.asarray(d["selected_keypoints"], dtype=int)
    p = selection.point
    fig = plt.figure(figsize=(15, 5))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    ax.scatter(*a.T, s=2, c="0.5", alpha=0.5, label="initial cloud")
    ax.scatter(*b.T, s=2, c="tab:red", alpha=0.4, label="goal cloud")
    if has_kp:
        ax.scatter(*ka.T, s=14, c="tab:blue", label="keypoints (initial)")
        ax.scatter(*kb.T, s=14, c="tab:orange", label="keypoints (goal)")
        disp = kb - ka
        ax.quiver(*ka.T, *disp.T, color="tab:blue", alpha=0.4, linewidth=0.6)
        ax.quiver(*ka[top].T, *disp[top].T, color="k", linewidth=1.5, label="top-M moves")
    ax.scatter(*p, s=200, c="gold", edgecolors="k", marker="*", label="chosen point")
    pts = np.concatenate([a, b])
    mid, half = (pts.max(0) + pts.min(0)) / 2, (pts.max(0) - pts.min(0)).max() / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.view_init(elev=25, azim=-60)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("3D")
    ax.legend(loc="upper left", fontsize=7)
    for k, (i, j, name) in enumerate(((0, 1, "top view (x, y)"), (1, 2, "side view (y, z)")), 2):
        ax2 = fig.add_subplot(1, 3, k)
        ax2.scatter(a[:, i], a[:, j], s=2, c="0.5", alpha=0.5)
        ax2.scatter(b[:, i], b[:, j], s=2, c="tab:red", alpha=0.4)
        if has_kp:
            ax2.scatter(ka[:, i], ka[:, j], s=14, c="tab:blue")
            ax2.scatter(kb[:, i], kb[:, j], s=14, c="tab:orange")
            for q in range(len(ka)):
                bold = q in set(top.tolist())
                ax2.annotate(
                    "",
                    xy=(kb[q, i], kb[q, j]),
                    xytext=(ka[q, i], ka[q, j]),
                    arrowprops={
                        "arrowstyle": "->",
                        "color": "k" if bold else "tab:blue",
                        "alpha": 1.0 if bold else 0.35,
                        "lw": 1.5 if bold else 0.6,
                    },
                )
        ax2.scatter([p[i]], [p[j]], s=260, c="gold", edgecolors="k", marker="*", zorder=5)
        ax2.set_aspect("equal", adjustable="datalim")
        ax2.set_xlabel("xyz"[i] + " (m)")
        ax2.set_ylabel("xyz"[j] + " (m)")
        ax2.set_title(name)
    fig.suptitle(
        f"manipulation point ({selection.method}): "
        f"[{p[0] * 1000:.1f}, {p[1] * 1000:.1f}, {p[2] * 1000:.1f}] mm"
        + (f"; {len(ka)} keypoints, top {len(top)} (black) averaged" if has_kp else "")
    )
    return save_figure(fig, path, dpi=100)


__all__ = [
    "DisplacementOracle",
    "plot_selection",
    "run_mp_evaluation",
    "select_from_files",
    "summarize_methods",
]
