"""`deformernet evaluate generalization`: servo to unseen goals, inside and outside the training
distribution, with the paper's protocol (docs/design.md 3 and 6); writes results, a box plot and a
success-rate curve.

Success at a tolerance t is final chamfer_paper < t (the loop's own test), over the episodes
whose goal starts at or above t; goals that start below t are counted apart (`start_below`),
never as successes. A rate at a t below the loop's tolerance (`--servo.success-chamfer-paper`)
is flagged: the loop stopped as soon as it got below its own tolerance (docs/servoing.md).

`--arms 2` servoes two-arm goals with a two-arm head, both points chosen as a pair;
`--goal-turn-deg A` one-arm goals that also turn the tool, with a rotation head;
`--compare-one-arm RUN` servoes the same goals with a one-arm translation model beside them.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Literal

import numpy as np

from deformernet.config import (
    COUNT,
    OUT_DIR,
    SEED,
    STIFFNESS_KPA,
    TARGET_VERTICES,
    Range,
    Scale,
    check_output_dir,
    scale_preset,
    write_csv,
)
from deformernet.control.config import (
    DEFAULT_PAIR_METHOD,
    DEFAULT_PAIR_ORDER,
    GraspArgs,
    GraspChoice,
    Regrasp,
    RegraspArgs,
)
from deformernet.control.servo import ServoConfig, ShapeServo
from deformernet.data.config import ROTATION_GRASP_MIN_VERTICES, pose_world
from deformernet.evaluation.episodes import (
    PAIR_ORACLE,
    GoalEpisode,
    TwoArmEpisode,
    goal_episodes,
    servo_two_arm_with_regrasps,
    servo_with_regrasps,
    two_arm_goal_episodes,
    two_arm_rows,
)
from deformernet.evaluation.error_sources import diagnose, summarize_error_sources
from deformernet.evaluation.plots import box_plot, success_curve
from deformernet.evaluation.runner import EvaluationRun, write_results_json
from deformernet.evaluation.view import ViewOptions, check_view_options, make_viewer
from deformernet.geometry.rotation import rotation_vector
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.objects import ObjectArgs, ObjectOptions, check_shape, check_stiffness_class
from deformernet.sim.scene import SimConfig
from deformernet.sim.world import SimWorld, WorldConfig

SCALES: dict[Scale, tuple[int, int, int]] = {"default": (2, 2, 2), "paper": (10, 10, 10)}
"""(inside objects, outside objects, goals per object)."""

MP_NOTE = "oracle: the manipulation point that generated the goal"

TOLERANCES = (0.1, 0.15, 0.2)
"""chamfer_paper tolerances the summary reports success at."""

CURVE_TOLERANCES = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4)
"""The tolerances of the success-vs-tolerance table (`success_vs_tolerance` in results.json),
read off the curve of `success_vs_tolerance.png` (0.05 to 0.4) as in the paper's figure."""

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
    "fine_steps",
    "seconds",
    "stop_reason",
    "start_below_tol",
    "success",
    "mp_method",
    "grasp_attempts",
    "first_final_chamfer_paper",
    "oracle_final_chamfer_paper",
    "miss_cause",
    "reach_chamfer_paper",
    "move_left_chamfer_paper",
    "camera_pose",
    "object",
)

MODE_FIELDS = (
    "arms",
    "pair_method",
    "goal_turn_deg",
    "final_rotation_error_deg",
    "one_arm_final_chamfer_paper",
    "one_arm_success",
    "one_arm_rotation_final_chamfer_paper",
    "one_arm_rotation_success",
)
"""results.csv columns of the two-arm, turned-goal and one-arm-comparison runs (only there)."""

POSE_SEED_KEY = 0xCA7
"""Spawn key of the evaluation's camera-pose seeds (training draws use the reset seeds)."""


TRAIN_HINT = {
    "two-arm": "leave --checkpoint out for the shipped two-arm generalist, or train one with "
    "`deformernet generate --world.arms 2` then `deformernet train --model.arms 2`",
    "rotation": "no rotation model ships yet; train one with `deformernet generate "
    "--rotation-max-deg A` then `deformernet train --model.rotation`",
}
"""How to get the model a two-arm or turned-goal run needs (its refusals say it)."""


@dataclass
class GeneralizationConfig(ViewOptions):
    """Evaluate a checkpoint on goals it has never seen, inside and outside its training range.

    It runs several object types (shape x stiffness), so `shape` and `stiffness` are tuples of
    its own, beside `target_vertices` and `obj`, instead of the one-type `sim.objects.ObjectChoice`
    block; inside and outside are both evaluated (`objects_inside`, `objects_outside`)."""

    shape: tuple[str, ...] = ("box",)
    """One or more of box, cylinder, hemisphere (each object type evaluated with its own model)."""
    stiffness: Annotated[tuple[int, ...], STIFFNESS_KPA] = (5,)
    """One or more stiffness classes (kPa: 1, 5, 10); object types are shape x stiffness."""
    checkpoint: tuple[Path, ...] = ()
    """One model folder for every type (e.g. a generalist), or one per object type in
    shape-major order (box 1, box 5, ..., cylinder 1, ...); `shipped:<name>` names a shipped
    model (`shipped:box_5kpa`); empty: --models-dir, else the shipped generalist, else the
    type's shipped model."""
    models_dir: Path | None = None
    """Folder holding one `<shape>_<k>kpa` model or run folder per object type (types missing
    there use the shipped model)."""
    out: Annotated[Path, OUT_DIR] = Path("eval_generalization")
    scale: Scale = "default"
    """default: 2 inside + 2 outside objects x 2 goals; paper: 10 + 10 x 10."""
    objects_inside: Annotated[int | None, Range(ge=0, le=1_000_000)] = None
    objects_outside: Annotated[int | None, Range(ge=0, le=1_000_000)] = None
    goals_per_object: Annotated[int | None, COUNT] = None
    seed: Annotated[int, SEED] = 424242
    """Goal seed; the training data used other seeds (0 and 1 in the documented runs)."""
    target_vertices: Annotated[int, TARGET_VERTICES] = 500
    obj: ObjectArgs = field(default_factory=ObjectOptions)
    """`--object ellipsoid` (or a mesh file ...) servoes that object with the `--shape` model."""
    grasp: GraspArgs = field(default_factory=GraspChoice)
    """Where the tool grasps (`--mp-method`, default auto: never the oracle) and its models."""
    pair_method: Literal[
        "auto", "pair-coverage", "pair-predictor", "pair-joint", "pair-alternate"
    ] = "auto"
    """With --arms 2, how both grasp points are chosen, as a pair, from the initial and goal
    clouds: auto (default) is pair-alternate; pair-coverage (no model), pair-predictor the
    one-arm dense predictor's scores as the need to cover (--mp-predictor or the shipped one),
    pair-joint the two-arm dense predictor's joint probability (--mp-predictor or the shipped
    two-arm one), pair-alternate the two taking turns over the re-grasps (pair-coverage first);
    never the oracle, which `--mp-method oracle` names (the goal's own two points)."""
    pair_order: Literal["wider-gap", "as-chosen"] = DEFAULT_PAIR_ORDER
    """With --arms 2, which arm takes which chosen point: wider-gap (default) the assignment
    whose instruments pass farther apart, as-chosen the selector's order (arm 0 the point that
    scores more alone)."""
    regrasp: RegraspArgs = field(default_factory=Regrasp)
    """After a miss: `--regrasps`, `--regrasp-radius-mm`, `--regrasp-above`,
    `--return-to-best`."""
    tolerances: Annotated[tuple[float, ...], Range(gt=0, le=10)] = TOLERANCES
    """chamfer_paper tolerances the summary reports success at (from each final chamfer)."""
    camera_poses: Annotated[int, Range(ge=0, le=100_000)] = 0
    """0: the configured camera (`--world.viewpoints`, `--world.scene.camera.*`). N >= 1: N
    camera poses drawn from the envelope (`--world.envelope.*`, docs/objects.md) with seeds
    that no training run used, each evaluated on its own goals; results per pose and overall."""
    beyond_envelope: bool = False
    """With --camera-poses: draw each pose outside the envelope (elevation, distance or field of
    view beyond it) instead of inside."""
    oracle_beside: bool = False
    """Also servo every goal from the grasp that made it (the oracle, simulation only) and
    record it beside the chosen grasp's result (`oracle_*` columns, `oracle_success`)."""
    error_sources: bool = False
    """With --mp-method oracle (simulation only): per episode, the model's error against the
    true move still to go at every observation, the sensing floor, whether one straight tool
    move reaches the goal, and the cause of each miss (`evaluation.error_sources`);
    results.json `error_sources`."""
    arms: Annotated[int, Range(ge=1, le=2)] = 1
    """1: one arm (the default). 2: two-arm goals (`build_two_arm_goal`) servoed by a two-arm
    head (--checkpoint; default: the shipped two-arm generalist), both grasp points chosen as a
    pair by --pair-method."""
    goal_turn_deg: Annotated[float, Range(ge=0, le=180)] = 0.0
    """0: goals without a turn. A > 0: each goal also turns the tool by up to A degrees (with
    --arms 2, each arm's tool); one arm servoes them with a rotation head (--checkpoint)."""
    compare_one_arm: Path | None = None
    """With --arms 2 or --goal-turn-deg: a one-arm translation model (run folder or
    `shipped:<name>`) that servoes the same goals from the same first grasp (moving arm 0 only),
    recorded beside (`one_arm_*` columns; results.json `compare_one_arm`)."""
    compare_one_arm_rotation: Path | None = None
    """With --arms 2 and --goal-turn-deg: a one-arm rotation model (run folder or
    `shipped:<name>`) that servoes the same goals from the same first grasp, arm 0 moving and
    turning, arm 1 holding still (`one_arm_rotation_*` columns; results.json
    `compare_one_arm_rotation`)."""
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
    i, o, g = scale_preset(SCALES, cfg.scale)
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


def _checkpoints(
    cfg: GeneralizationConfig, types: list[tuple[str, int]], mode: str = "one-arm"
) -> dict[str, Path]:
    """Model folder per object type: --checkpoint (one for every type, or one per type in
    order), else --models-dir, else shipped: the generalist (one arm) or the two-arm generalist
    (--arms 2) when it ships; a turned-goal run needs --checkpoint."""
    from deformernet.models.zoo import TWO_ARM_GENERALIST, resolve_checkpoint, shipped_generalist

    default = None
    if mode == "two-arm" and not cfg.checkpoint and cfg.models_dir is None:
        default = shipped_generalist("models", TWO_ARM_GENERALIST)
    if mode != "one-arm" and not cfg.checkpoint and cfg.models_dir is None and default is None:
        raise ValueError(f"{_mode_flag(cfg)}: needs --checkpoint RUN of {_HEADS[mode]}; "
                         f"{TRAIN_HINT[mode]}")  # fmt: skip

    if cfg.checkpoint and len(cfg.checkpoint) not in (1, len(types)):
        raise ValueError(
            f"checkpoint: give one for every type or one per object type ({len(types)}: "
            f"{', '.join(_type_name(*t) for t in types)}), got {len(cfg.checkpoint)}"
        )
    if cfg.models_dir is not None and not Path(cfg.models_dir).is_dir():
        raise FileNotFoundError(f"--models-dir {cfg.models_dir}: no such folder")
    paths = {}
    for i, (s, k) in enumerate(types):
        given = cfg.checkpoint[i if len(cfg.checkpoint) > 1 else 0] if cfg.checkpoint else default
        if given is None and cfg.models_dir is not None:
            candidate = Path(cfg.models_dir) / _type_name(s, k)
            given = candidate if candidate.exists() else None
        paths[_type_name(s, k)] = resolve_checkpoint(given, s, k)
    return paths


_HEADS = {
    "one-arm": "a one-arm translation head (3 outputs)",
    "two-arm": "a two-arm head (6 outputs)",
    "rotation": "a one-arm rotation head (9 outputs)",
}


def _mode_flag(cfg: GeneralizationConfig) -> str:
    return "--arms 2" if cfg.arms == 2 else f"--goal-turn-deg {cfg.goal_turn_deg:g}"


def check_mode(cfg: GeneralizationConfig) -> str:
    """Validate --arms, --goal-turn-deg, --compare-one-arm and --mp-method together, one line
    naming the option; the run's mode: `one-arm`, `two-arm` or `rotation` (one arm, turned)."""
    arms, turn = cfg.arms, cfg.goal_turn_deg
    if isinstance(arms, bool) or arms not in (1, 2):
        raise ValueError(f"--arms: 1 or 2, got {arms!r}")
    if isinstance(turn, bool) or not (isinstance(turn, (int, float)) and 0 <= turn <= 180):
        raise ValueError(f"--goal-turn-deg: degrees in [0, 180], got {turn!r}")
    if cfg.world.arms != 1:
        raise ValueError("--world.arms: the evaluation sets it; give --arms 2 instead")
    mode = "two-arm" if arms == 2 else "rotation" if turn > 0 else "one-arm"
    method = cfg.grasp.mp_method
    if arms == 1 and cfg.pair_method != "auto":
        raise ValueError(f"--pair-method {cfg.pair_method}: chooses two points, for --arms 2")
    if arms == 1 and cfg.pair_order != DEFAULT_PAIR_ORDER:
        raise ValueError(f"--pair-order {cfg.pair_order}: orders two points, for --arms 2")
    if arms == 2 and method not in ("auto", PAIR_ORACLE):
        raise ValueError(
            f"--mp-method {method}: chooses one point; with --arms 2 the pair is chosen by "
            f"--pair-method (auto: {DEFAULT_PAIR_METHOD}), or the goal's own by --mp-method oracle"
        )
    if cfg.compare_one_arm is not None and mode == "one-arm":
        raise ValueError("--compare-one-arm: compares with --arms 2 or --goal-turn-deg > 0 only")
    if cfg.compare_one_arm_rotation is not None and not (arms == 2 and turn > 0):
        raise ValueError(
            "--compare-one-arm-rotation: compares on two-arm goals that turn the tools only "
            "(--arms 2 --goal-turn-deg A)"
        )
    if cfg.error_sources and mode != "one-arm":
        raise ValueError(
            f"--error-sources: one-arm goals without a turn only, not {_mode_flag(cfg)}"
        )
    k = cfg.world.scene.sim.grasp_min_vertices
    if turn > 0 and k != SimConfig().grasp_min_vertices and k < ROTATION_GRASP_MIN_VERTICES:
        raise ValueError(
            f"--goal-turn-deg: turning the tool needs at least {ROTATION_GRASP_MIN_VERTICES} "
            f"held vertices, got --world.scene.sim.grasp-min-vertices {k}; leave it at its "
            f"default (raised to {ROTATION_GRASP_MIN_VERTICES}) or give more"
        )
    return mode


def eval_world(cfg: GeneralizationConfig) -> WorldConfig:
    """A copy of --world for the run: `arms` from --arms and, for turned goals, the tool's full
    pose with the default grasp patch widened so that it turns with the tool (as data with
    turns is made; docs/simulation.md "Tool pose")."""
    world = copy.deepcopy(cfg.world)
    if cfg.arms == 2:
        world = replace(world, arms=2)
    if cfg.goal_turn_deg > 0:
        world = pose_world(world)
    return world


def _load_policy(path: Path, mode: str) -> object:
    """The servo policy of `path` for the run's mode; a model of another head is refused in one
    line naming the head needed (and how to train it)."""
    from deformernet.models.policy import (
        DeformerNetPosePolicy,
        DeformerNetTwoArmPolicy,
        load_policy,
    )

    policy = load_policy(path)
    kind = (
        "two-arm" if isinstance(policy, DeformerNetTwoArmPolicy)
        else "rotation" if isinstance(policy, DeformerNetPosePolicy)
        else "one-arm"
    )  # fmt: skip
    if kind != mode:
        flag = {"one-arm": "--checkpoint", "two-arm": "--arms 2", "rotation": "--goal-turn-deg"}
        hint = f"; {TRAIN_HINT[mode]}" if mode in TRAIN_HINT else ""
        raise ValueError(
            f"{path}: {_HEADS[kind]}, where this needs {_HEADS[mode]}"
            + (f" (evaluate it with {flag[kind]})" if kind != "one-arm" else "")
            + hint
        )
    return policy


def _selector(cfg: GeneralizationConfig, shape: str, kpa: int) -> tuple[object | None, str]:
    """(selector, note) for an object type: with --arms 2 the --pair-method selector (auto:
    pair-coverage), or None for --mp-method oracle (the goal's own points); else
    `resolve_grasp`'s."""
    generic = cfg.obj.object is not None
    if cfg.arms == 1:
        from deformernet.control.manipulation_point import resolve_grasp  # torch: lazy

        selector, _, note = resolve_grasp(cfg.grasp, shape, kpa, cfg.seed, generic=generic)
        return selector, note
    if cfg.grasp.mp_method == PAIR_ORACLE:
        return None, "oracle: the two points that generated the goal"
    from deformernet.control.manipulation_point import SelectorRequest
    from deformernet.control.pair_selection import build_pair_selector

    req = SelectorRequest(
        shape, int(kpa), predictor_checkpoint=cfg.grasp.mp_predictor, seed=cfg.seed,
        generic=generic,
    )  # fmt: skip
    method = DEFAULT_PAIR_METHOD if cfg.pair_method == "auto" else cfg.pair_method
    return build_pair_selector(method, req)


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
    cfg.regrasp.validate()
    types = [(s, k) for s in cfg.shape for k in cfg.stiffness]
    n_in, n_out, n_goals = _counts(cfg)
    check_output_dir(cfg.out)
    check_view_options(cfg)
    check_camera_poses(cfg)
    mode = check_mode(cfg)
    if cfg.error_sources and cfg.grasp.mp_method != "oracle":
        raise ValueError(
            "--error-sources: needs --mp-method oracle (the move still to go is defined from "
            f"the grasp that made the goal), got --mp-method {cfg.grasp.mp_method}"
        )
    if policies is None:
        paths = _checkpoints(cfg, types, mode)
        policies = {t: _load_policy(p, mode) for t, p in paths.items()}
        sources = {t: str(p) for t, p in paths.items()}
    else:  # injected (tests): keyed by object type or by shape
        policies = {_type_name(s, k): policies.get(_type_name(s, k), policies.get(s))
                    for s, k in types}  # fmt: skip
        sources = {t: "injected" for t in policies}
    compare = {
        prefix: _load_policy(path, kind)
        for prefix, path, kind in (
            ("one_arm_", cfg.compare_one_arm, "one-arm"),
            ("one_arm_rotation_", cfg.compare_one_arm_rotation, "rotation"),
        )
        if path is not None
    }
    poses = pose_plan(cfg)
    run = EvaluationRun(
        "evaluate generalization",
        cfg,
        cfg.out,
        _plan_keys(cfg, types, poses),
        progress=cfg.progress,
        defaults_left_out=MODE_DEFAULTS,
    )
    with run:
        selectors, mp_notes = {}, {}
        for s, k in types:
            selectors[_type_name(s, k)], mp_notes[_type_name(s, k)] = _selector(cfg, s, k)
        # a copy of the world config: the poses below change its camera settings
        world = run.closing(SimWorld(eval_world(cfg)))
        viewer = make_viewer(cfg, "generalization")
        if viewer is not None:
            run.closing(viewer)
        for pose, goal_seed, view_seed in poses:
            if pose is not None:
                world.config.viewpoints = "beyond-envelope" if cfg.beyond_envelope else "envelope"
                world.config.viewpoint_seed = view_seed
            for shape, stiffness in types:
                name = _type_name(shape, stiffness)
                servo = ShapeServo(
                    policies[name], SimRobot(world), SimCamera(world), cfg.servo, observer=viewer
                )
                beside = {
                    prefix: ShapeServo(policy, SimRobot(world), SimCamera(world), cfg.servo)
                    for prefix, policy in compare.items()
                }
                for inside, n_obj in ((True, n_in), (False, n_out)):

                    def done(i: int, g: int, at=(pose, name, inside)) -> bool:
                        return run.done(episode_key(*at, i, g))

                    episodes = two_arm_goal_episodes if cfg.arms == 2 else goal_episodes
                    for ep in episodes(
                        world,
                        shape,
                        stiffness,
                        inside,
                        n_obj,
                        n_goals,
                        goal_seed,
                        cfg.target_vertices,
                        selectors[name],
                        objects=cfg.obj,
                        skip=done,
                        turn_max_deg=float(cfg.goal_turn_deg),
                        **({"pair_order": cfg.pair_order} if cfg.arms == 2 else {}),
                    ):
                        row = {
                            "object_type": name,
                            "shape": shape,
                            "stiffness_kpa": stiffness,
                            "inside": inside,
                            **_run_episode(
                                cfg, world, servo, selectors[name], ep, loop_tol, beside
                            ),
                            "camera_pose": pose,
                        }
                        if world.viewpoint is not None:
                            row["viewpoint"] = world.viewpoint.to_dict()
                            row["viewpoint_redraws"] = list(world.viewpoint_redraws)
                        key = episode_key(pose, name, inside, ep.object_index, ep.goal_index)
                        run.add(key, row, final_mm=f"{row['final_chamfer_mm']:.1f}")
    episodes = run.rows
    fields = {
        "metric_note": "chamfer_paper: goal->current norm on 1024 FPS points (m); chamfer_mm: "
        "symmetric mean, mm",
        "manipulation_point": "; ".join(
            note if len(types) == 1 else f"{t}: {note}" for t, note in mp_notes.items()
        ),
        "checkpoints": sources,
        "regrasps": cfg.regrasp.regrasps,
        "regrasp_radius_mm": cfg.regrasp.regrasp_radius_mm,
        "regrasp_above": cfg.regrasp.regrasp_above,
        "return_to_best": cfg.regrasp.return_to_best,
        "regrasp_note": "after a miss, a method that ranks points (predictor, random) grasps its "
        "next-best point at least regrasp_radius_mm from those tried, up to regrasps times, "
        "after a miss at or above regrasp_above x the tolerance; the row's result is its last "
        "attempt, which with return_to_best is a re-run from the best earlier grasp when the "
        "last one ended farther off (attempt_final_chamfer_paper: every attempt's; "
        "first_final_chamfer_paper: the first grasp's)",
        "seed": cfg.seed,
        "success_chamfer_paper": loop_tol,
        "loop_tolerance_chamfer_paper": loop_tol,
        "tolerances": list(tolerances),
        "tolerance_note": tolerance_note(loop_tol, tolerances),
        "summary": summarize(episodes, loop_tol, tolerances),
        "camera_poses": cfg.camera_poses,
        "beyond_envelope": cfg.beyond_envelope,
        "summary_by_pose": summarize_poses(episodes, loop_tol, tolerances),
        "oracle_beside": summarize_oracle(episodes, tolerances) if cfg.oracle_beside else None,
        "error_sources": summarize_error_sources(episodes, loop_tol) if cfg.error_sources else None,
    }
    results = run.results(fields)
    if mode != "one-arm" or compare:
        results.update(mode_results(cfg, mode, episodes, tolerances))
        results["episodes"] = results.pop("episodes")  # last, as in a one-arm run
        results["wall_seconds"] = results.pop("wall_seconds")
    write_results(cfg.out, results)
    return results


def _attempts_columns(ep: GoalEpisode | TwoArmEpisode, records: list, below: bool) -> dict:
    """The row columns every episode shares: the goal's indices, the last attempt's summary, the
    start (the first attempt's), steps and seconds over all attempts, and success, which a goal
    that starts below the loop's tolerance is not (it is counted apart)."""
    first, rec = records[0], records[-1]
    return {
        "object_index": ep.object_index,
        "goal_index": ep.goal_index,
        **rec.summary(),
        "initial_chamfer_paper": first.chamfer_paper[0],
        "initial_chamfer_mm": first.chamfer_mm[0],
        "steps": sum(r.steps for r in records),
        "seconds": sum(r.seconds for r in records),
        "start_below_tol": below,
        "success": bool(rec.success and not below),
        "young_pa": ep.params.young,
        "dims": ep.params.dims,
    }


def _run_episode(
    cfg: GeneralizationConfig,
    world: SimWorld,
    servo: ShapeServo,
    selector: object,
    ep: object,
    loop_tol: float,
    compare: dict[str, ShapeServo] | None = None,
) -> dict:
    """Servo one goal from the chosen grasp (re-grasping after a miss when the method ranks
    points) and, with `oracle_beside`, from the grasp that made it, and with `compare` (the
    one-arm models, by column prefix) from the first grasp; one results row."""
    if isinstance(ep, TwoArmEpisode):
        return _run_two_arm_episode(cfg, world, servo, selector, ep, loop_tol, compare)
    first_error, first_start = ep.mp_error_mm, ep.start_state
    records, tried, below, returned = servo_with_regrasps(
        world,
        lambda: servo.run(ep.goal_cloud),
        ep,
        selector,
        cfg.regrasp,
        loop_tol,
    )
    first, rec = records[0], records[-1]
    row = {
        **_attempts_columns(ep, records, below),
        "manipulation_point": ep.manipulation_point.tolist(),
        "mp_method": ep.mp_method,
        "grasp_point": ep.grasp_point.tolist(),
        "mp_error_mm": ep.mp_error_mm,
        "grasp_attempts": len(records),
        "grasp_points": [p.tolist() for p in tried],
        "first_final_chamfer_paper": first.chamfer_paper[-1],
        "attempt_final_chamfer_paper": [r.chamfer_paper[-1] for r in records],
        "chamfer_paper_trace": list(rec.chamfer_paper),
        "phases": list(rec.phases),
        "returned_to_best": returned,
        "first_stop_reason": first.stop_reason,
        "first_mp_error_mm": first_error,
        "timings_s": {k: sum(r.timings.get(k, 0.0) for r in records) for k in rec.timings},
        "object": ep.params.label,
    }
    if cfg.error_sources:
        row.update(
            diagnose(
                servo,
                world,
                ep.goal_cloud,
                ep.goal_state,
                ep.goal_tool_position,
                ep.oracle_start_state,
                rec,
                loop_tol,
            )
        )
    turns = None if ep.goal_turn is None else [(ep.goal_turn, ep.goal_tool_rotation)]
    row.update(_turn_columns(world, turns))
    if cfg.oracle_beside:
        row.update(_oracle_columns(world, servo, ep.oracle_start_state, ep.goal_cloud, below))
    row.update(_compare_columns(world, compare, first_start, ep.goal_cloud, below, turns))
    return row


def _turn_columns(world: SimWorld, turns: list[tuple] | None, prefix: str = "") -> dict:
    """For turned goals (`turns`: per arm, the goal's turn vector and tool rotation, or None
    for an arm not turned): the goal's turn and how far (degrees) each tool's rotation now is
    from the goal's; one value with one arm, a list with two. Empty without turns."""
    if turns is None:
        return {}
    goal, left = [], []
    for arm, (vector, rotation) in enumerate(turns):
        goal.append(None if vector is None else float(np.degrees(np.linalg.norm(vector))))
        if rotation is None:
            left.append(None)
            continue
        now = world.tool_rotation(arm)
        left.append(float(np.degrees(np.linalg.norm(rotation_vector(rotation.T @ now)))))
    one = len(turns) == 1
    out = {f"{prefix}final_rotation_error_deg": left[0] if one else left}
    return out if prefix else {"goal_turn_deg": goal[0] if one else goal, **out}


def _oracle_columns(
    world: SimWorld, servo: ShapeServo, start: dict, goal_cloud: np.ndarray, below: bool
) -> dict:
    """With --oracle-beside: the same servo run from `start` (the grasp that made the goal), as
    `oracle_*` columns."""
    world.set_state(start)
    rec = servo.run(goal_cloud)
    return {
        "oracle_final_chamfer_paper": rec.chamfer_paper[-1],
        "oracle_final_chamfer_mm": rec.chamfer_mm[-1],
        "oracle_success": bool(rec.success and not below),
    }


def _compare_columns(
    world: SimWorld,
    compare: dict[str, ShapeServo] | None,
    start: dict,
    goal_cloud: np.ndarray,
    below: bool,
    turns: list[tuple] | None,
) -> dict:
    """With --compare-one-arm (and --compare-one-arm-rotation): each one-arm model servoed from
    `start` (the first grasp; with two arms it moves arm 0, arm 1 holding still), as columns
    under its prefix (`one_arm_*`, `one_arm_rotation_*`)."""
    out: dict = {}
    for prefix, servo in (compare or {}).items():
        world.set_state(start)
        rec = servo.run(goal_cloud)
        out.update({
            f"{prefix}final_chamfer_paper": rec.chamfer_paper[-1],
            f"{prefix}final_chamfer_mm": rec.chamfer_mm[-1],
            f"{prefix}steps": rec.steps,
            f"{prefix}success": bool(rec.success and not below),
            **_turn_columns(world, turns, prefix),
        })  # fmt: skip
    return out


def _run_two_arm_episode(
    cfg: GeneralizationConfig,
    world: SimWorld,
    servo: ShapeServo,
    selector: object,
    ep: TwoArmEpisode,
    loop_tol: float,
    compare: dict[str, ShapeServo] | None,
) -> dict:
    """`_run_episode` for a two-arm goal: the chosen pair (re-grasping the next pair after a
    miss), the oracle's pair beside, the one-arm model beside; one results row."""
    first_start, first_errors = ep.start_state, ep.mp_errors_mm
    attempts = servo_two_arm_with_regrasps(
        world, lambda: servo.run(ep.goal_cloud), ep, selector, cfg.regrasp, loop_tol
    )
    records, below = attempts.records, attempts.below
    goal = ep.goal
    turned = goal.turn is not None or goal.turn2 is not None
    turns = [(goal.turn, goal.tool_rotation), (goal.turn2, goal.tool_rotation2)] if turned else None
    first, rec = records[0], records[-1]
    row = {
        **_attempts_columns(ep, records, below),
        "arms": 2,
        "manipulation_points": goal.manipulation_points.tolist(),
        "mp_method": ep.pair_method,
        "pair_method": ep.pair_method,
        "grasp_pair": ep.grasp_points.tolist(),
        "mp_errors_mm": ep.mp_errors_mm.tolist(),
        "first_mp_errors_mm": first_errors.tolist(),
        "separation_mm": float(np.linalg.norm(ep.grasp_points[0] - ep.grasp_points[1]) * 1e3),
        "blocked_moves": int(sum(rec.blocked)),
        "grasp_attempts": len(records),
        "attempts": two_arm_rows(ep, attempts),
        "first_final_chamfer_paper": first.chamfer_paper[-1],
        "attempt_final_chamfer_paper": [r.chamfer_paper[-1] for r in records],
        "chamfer_paper_trace": list(rec.chamfer_paper),
        "phases": list(rec.phases),
        "returned_to_best": attempts.returned_to_best,
        "first_stop_reason": first.stop_reason,
        "timings_s": {k: sum(r.timings.get(k, 0.0) for r in records) for k in rec.timings},
        "object": ep.params.label,
        **_turn_columns(world, turns),
    }
    if cfg.oracle_beside:
        row.update(_oracle_columns(world, servo, goal.start_state, ep.goal_cloud, below))
    row.update(
        _compare_columns(
            world, compare, first_start, ep.goal_cloud, below, turns if turned else None
        )
    )
    return row


def mode_results(
    cfg: GeneralizationConfig, mode: str, episodes: list[dict], tolerances: tuple[float, ...]
) -> dict:
    """results.json's keys of a two-arm, turned-goal or compared run (none in a one-arm run)."""
    out: dict = {"arms": cfg.arms, "goal_turn_deg": float(cfg.goal_turn_deg), "mode": mode}
    if cfg.arms == 2:
        out["pair_methods"] = sorted({str(e.get("pair_method")) for e in episodes})
        out["pair_order"] = cfg.pair_order
    if cfg.goal_turn_deg > 0:
        out["rotation"] = {
            key: {
                "median_goal_turn_deg": _median_flat(sel, "goal_turn_deg"),
                "median_final_rotation_error_deg": _median_flat(sel, "final_rotation_error_deg"),
                "median_one_arm_final_rotation_error_deg": _median_flat(
                    sel, "one_arm_final_rotation_error_deg"
                ),
                "median_one_arm_rotation_final_rotation_error_deg": _median_flat(
                    sel, "one_arm_rotation_final_rotation_error_deg"
                ),
            }
            for key, sel in _groups(episodes).items()
        }
    if cfg.compare_one_arm is not None:
        out["compare_one_arm"] = {
            "checkpoint": str(cfg.compare_one_arm),
            "note": "the same goals servoed by the one-arm translation model from the first grasp"
            + (" (arm 0 moves, arm 1 holds still)" if cfg.arms == 2 else " (no turn)"),
            **summarize_beside(episodes, tolerances, "one_arm"),
        }
    if cfg.compare_one_arm_rotation is not None:
        out["compare_one_arm_rotation"] = {
            "checkpoint": str(cfg.compare_one_arm_rotation),
            "note": "the same goals servoed by the one-arm rotation model from the first grasp "
            "(arm 0 moves and turns, arm 1 holds still)",
            **summarize_beside(episodes, tolerances, "one_arm_rotation"),
        }
    return out


def _median_flat(sel: list[dict], k: str) -> float | None:
    """Median of a column whose cells are numbers or per-arm lists (None left out)."""
    values = [v for e in sel for v in np.atleast_1d(np.asarray(e.get(k), dtype=object))]
    values = [float(v) for v in values if v is not None]
    return float(np.median(values)) if values else None


def pose_plan(cfg: GeneralizationConfig) -> list[tuple[int | None, int, int | None]]:
    """(pose index or None, goal seed, camera seed) per camera pose of the run: one entry with
    the configured camera, or `camera_poses` poses, each with its own goals and camera seed
    (drawn from `seed` under a key no training draw uses)."""
    if cfg.camera_poses == 0:
        return [(None, cfg.seed, None)]
    plan = []
    for p in range(cfg.camera_poses):
        ss = np.random.SeedSequence(cfg.seed, spawn_key=(POSE_SEED_KEY, p))
        goal_seed, view_seed = (int(v) for v in ss.generate_state(2))
        plan.append((p, goal_seed, view_seed))
    return plan


def episode_key(pose: int | None, object_type: str, inside: bool, i: int, g: int) -> str:
    """The name of one episode's row file: pose, object type, inside/outside, object, goal."""
    where = "" if pose is None else f"pose{pose}-"
    return f"{where}{object_type}-{'inside' if inside else 'outside'}-o{i}-g{g}"


def _plan_keys(cfg: GeneralizationConfig, types: list, poses: list) -> list[str]:
    n_in, n_out, n_goals = _counts(cfg)
    return [
        episode_key(pose, _type_name(s, k), inside, i, g)
        for pose, _, _ in poses
        for s, k in types
        for inside, n in ((True, n_in), (False, n_out))
        for i in range(n)
        for g in range(n_goals)
    ]


MODE_DEFAULTS = {
    "arms": 1,
    "goal_turn_deg": 0.0,
    "compare_one_arm": None,
    "compare_one_arm_rotation": None,
}
"""Options left out of the resume record at these values (a one-arm run's record is the same
as before these options existed)."""


def summarize_poses(episodes: list[dict], loop_tol: float, tolerances: tuple[float, ...]) -> dict:
    """Per camera pose (when the run drew poses): success at each tolerance inside and outside
    the training sizes, the viewpoint, and how many draws were refused as degenerate."""
    out: dict[str, dict] = {}
    for pose in dict.fromkeys(e.get("camera_pose") for e in episodes):
        if pose is None:
            continue
        sel = [e for e in episodes if e.get("camera_pose") == pose]
        entry: dict = {"viewpoint": sel[0].get("viewpoint")}
        entry["redraws"] = sum(len(e.get("viewpoint_redraws", [])) for e in sel)
        for side, inside in (("inside", True), ("outside", False)):
            part = [e for e in sel if e["inside"] == inside]
            entry[side] = {f"{t:g}": success_at(part, t, loop_tol) for t in tolerances}
        out[str(pose)] = entry
    return out


def summarize_oracle(episodes: list[dict], tolerances: tuple[float, ...]) -> dict:
    """Chosen grasp against the oracle's on the same goals, inside and outside, at each t."""
    return summarize_beside(episodes, tolerances, "oracle")


def summarize_beside(episodes: list[dict], tolerances: tuple[float, ...], name: str) -> dict:
    """The run's result against a run beside it on the same goals (`<name>_final_chamfer_paper`
    columns), inside and outside, at each t: successes of each over the goals evaluated."""
    out: dict[str, dict] = {}
    col = f"{name}_final_chamfer_paper"
    for side, inside in (("inside", True), ("outside", False)):
        part = [e for e in episodes if e["inside"] == inside and col in e]
        row = {}
        for t in tolerances:
            ev = [e for e in part if e["initial_chamfer_paper"] >= t]
            row[f"{t:g}"] = {
                "evaluated": len(ev),
                "chosen": sum(e["final_chamfer_paper"] < t for e in ev),
                name: sum(e[col] < t for e in ev),
            }
        out[side] = row
    return out


def format_beside(table: dict, name: str) -> str:
    """`summarize_beside` as text: per side and tolerance, the run's and `name`'s successes."""
    lines = []
    for side, row in table.items():
        if side not in ("inside", "outside"):
            continue
        cells = "  ".join(
            f"@{t}: {v['chosen']}/{v['evaluated']} vs {v[name]}/{v['evaluated']}"
            for t, v in row.items()
        )
        lines.append(f"{side:8s} {cells}")
    return f"this run vs {name.replace('_', '-')} (successes/evaluated):\n" + "\n".join(lines)


def check_camera_poses(cfg: GeneralizationConfig) -> None:
    """--camera-poses is a whole number >= 0, --beyond-envelope needs it, and drawn poses need
    a valid envelope; one line naming the option."""
    n = cfg.camera_poses
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"--camera-poses: must be a whole number >= 0, got {n!r}")
    if cfg.beyond_envelope and n == 0:
        raise ValueError("--beyond-envelope: needs --camera-poses N (N >= 1)")
    if n and cfg.world.viewpoints != "fixed":
        raise ValueError(
            "--camera-poses: draws its own poses; leave --world.viewpoints at fixed with it"
        )
    if n and cfg.world.scene.cameras != 1:
        raise ValueError(
            "--camera-poses: draws one camera per pose; use --world.scene.cameras 1 with it"
        )
    if n:
        cfg.world.envelope.validate()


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


def _groups(episodes: list[dict]) -> dict[str, list[dict]]:
    """The episodes per object type (and object, when not the type's own shape) and
    inside/outside, keyed `box_5kpa/inside`, in evaluation order."""
    out: dict[str, list[dict]] = {}
    for ot in dict.fromkeys(e["object_type"] for e in episodes):  # in evaluation order
        for inside in (True, False):
            sel = [e for e in episodes if e["object_type"] == ot and e["inside"] == inside]
            if not sel:
                continue
            obj = sel[0].get("object", sel[0]["shape"])
            label = ot if obj == sel[0]["shape"] else f"{ot} on {obj}"
            out[f"{label}/{'inside' if inside else 'outside'}"] = sel
    return out


def _median(sel: list[dict], k: str) -> float | None:
    values = [e[k] for e in sel if e.get(k) is not None]
    return float(np.median(values)) if values else None


def summarize(
    episodes: list[dict], loop_tol: float = 0.2, tolerances: tuple[float, ...] = TOLERANCES
) -> dict:
    """Per object type and inside/outside: medians, success at each tolerance (goals that
    start below it left out and counted), steps and time."""
    out: dict[str, dict] = {}
    for key, sel in _groups(episodes).items():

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
                f"{t:g}": success_at(firsts, t, loop_tol) for t in sorted({*tolerances, loop_tol})
            },  # fmt: skip
            "regrasped": sum(1 for e in sel if e.get("grasp_attempts", 1) > 1),
            "mp_methods": sorted({str(e.get("mp_method")) for e in sel}),
            "mean_steps": float(np.mean([e["steps"] for e in sel])),
            "mean_seconds": float(np.mean([e["seconds"] for e in sel])),
        }
    return out


def tolerance_table(
    episodes: list[dict], loop_tol: float, tolerances: tuple[float, ...] = CURVE_TOLERANCES
) -> dict:
    """Success against tolerance as in the paper's figure, per group and over all episodes:
    success at each t (`success_at`: goals starting below t left out and counted), and per
    episode the median final chamfer_mm, steps, fine-phase steps and seconds, all at the loop's
    own tolerance (a rate at t below it is marked: the loop stopped before trying)."""

    def row(sel: list[dict]) -> dict:
        return {
            "episodes": len(sel),
            "success": {f"{t:g}": success_at(sel, t, loop_tol) for t in tolerances},
            "median_final_chamfer_mm": _median(sel, "final_chamfer_mm"),
            "median_final_chamfer_paper": _median(sel, "final_chamfer_paper"),
            "median_steps": _median(sel, "steps"),
            "median_fine_steps": _median(sel, "fine_steps"),
            "median_seconds": _median(sel, "seconds"),
        }

    groups = {key: row(sel) for key, sel in _groups(episodes).items()}
    return {
        "loop_tolerance_chamfer_paper": loop_tol,
        "tolerances": list(tolerances),
        "groups": groups,
        "all": row(episodes),
    }


def write_results(out: Path, results: dict) -> None:
    """results.json (with the success-vs-tolerance table added to `results` as
    `success_vs_tolerance` when missing), results.csv and the two figures."""
    episodes = results["episodes"]
    loop_tol = results.get("loop_tolerance_chamfer_paper", results.get("success_chamfer_paper"))
    if "success_vs_tolerance" not in results and episodes and loop_tol is not None:
        results["success_vs_tolerance"] = tolerance_table(episodes, float(loop_tol))
    write_results_json(out, results)
    extra = tuple(f for f in MODE_FIELDS if any(f in e for e in episodes))
    write_csv(out / "results.csv", episodes, EPISODE_FIELDS + extra)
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


def _value(v: float | None, fmt: str, width: int) -> str:
    return f"{'-':>{width}s}" if v is None else f"{v:{width}{fmt}}"


def format_tolerance_table(table: dict) -> str:
    """`tolerance_table` as text: one row per group and one over all episodes."""
    tols = [f"{t:g}" for t in table["tolerances"]]
    loop = f"{table['loop_tolerance_chamfer_paper']:g}"
    head = (
        f"{'success vs tolerance':30s} {'n':>3s}  "
        + "  ".join(f"{'@' + t:>13s}" for t in tols)
        + f"  {'final mm':>8s} {'steps':>5s} {'fine':>4s} {'s/ep':>6s}"
    )
    rows = [*table["groups"].items(), ("all", table["all"])]
    lines = [head]
    for key, v in rows:
        lines.append(
            f"{key:30s} {v['episodes']:3d}  "
            + "  ".join(_cell(v["success"][t]) for t in tols)
            + f"  {_value(v['median_final_chamfer_mm'], '.2f', 8)}"
            + f" {_value(v['median_steps'], '.1f', 5)} {_value(v['median_fine_steps'], '.1f', 4)}"
            + f" {_value(v['median_seconds'], '.1f', 6)}"
        )
    lines.append(
        f"@t: successes/evaluated rate (goals starting below t left out); * below the loop's "
        f"tolerance {loop}, where it stopped before trying; final mm (chamfer_mm), steps, fine "
        "(fine-phase steps) and s/ep: medians per episode"
    )
    return "\n".join(lines)
