"""`deformernet evaluate robustness`: success and final Chamfer against depth-sensor noise.

For every episode (object, manipulation point, goal target as in the env) and every noise level
(`sim/noise.py`: axial sigma(z) = sigma0 (z/z0)^2, dropout, flying pixels, a per-episode
extrinsic error), the policy servos with noisy observations towards a goal that is either

* `noisy`: recorded by the same noisy camera (the paper's "real goals": a goal shape captured by
  the sensor), or
* `clean`: rendered without noise (the paper's "simulated goals": a goal from a model).

Reported per level and goal mode: success rate and final Chamfer as the loop measured them (with
the noisy camera), and the same against the clean render of the final shape ("true"), which
separates "the shape is wrong" from "the sensor makes a right shape look wrong".
Episodes, objects and targets are shared by every level, so levels compare on identical goals.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, TypedDict

import numpy as np

from deformernet.config import (
    COUNT,
    FRACTION,
    OUT_DIR,
    SEED,
    Range,
    Scale,
    check_output_dir,
    scale_preset,
    write_csv,
)
from deformernet.control.servo import ServoConfig, ShapeServo, ToolTargetOracle
from deformernet.evaluation.plots import pyplot, save_figure
from deformernet.evaluation.runner import EvaluationRun, load_servo_policy, write_results_json
from deformernet.geometry import chamfer_mm, chamfer_paper
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.goals import build_goal
from deformernet.sim.noise import DepthNoise, DepthNoiseConfig
from deformernet.sim.objects import ObjectChoice, ObjectChoiceArgs, target_offset_range
from deformernet.sim.world import SimWorld, WorldConfig

GOAL_MODES = ("noisy", "clean")


class NoisePreset(TypedDict):
    """A scale's episodes and noise levels: (sigma0 mm at z0, dropout, flying-pixel
    probability, extrinsic deg, extrinsic mm) per level."""

    episodes: int
    levels: tuple[tuple[float, float, float, float, float], ...]


SCALES: dict[Scale, NoisePreset] = {
    "default": {
        "episodes": 2,
        "levels": (
            (0.0, 0.0, 0.0, 0.0, 0.0),
            (1.0, 0.1, 0.2, 0.25, 1.0),
            (3.0, 0.3, 0.5, 0.5, 2.0),
        ),
    },
    "paper": {
        "episodes": 20,
        "levels": (
            (0.0, 0.0, 0.0, 0.0, 0.0),
            (0.5, 0.05, 0.1, 0.1, 0.5),
            (1.0, 0.1, 0.2, 0.25, 1.0),
            (2.0, 0.2, 0.3, 0.5, 2.0),
            (3.0, 0.3, 0.4, 0.75, 3.0),
            (5.0, 0.4, 0.5, 1.0, 4.0),
        ),
    },
}


@dataclass
class RobustnessConfig:
    """Evaluate a checkpoint's success and final Chamfer against simulated sensor noise."""

    checkpoint: Path | None = None
    """Model folder; default: the shipped model for --shape/--stiffness."""
    oracle: bool = False
    """Use the oracle policy (moves the tool straight to the goal's tool position) instead of a
    model: the noise floor of the metric itself, and a check of the pipeline."""
    out: Annotated[Path, OUT_DIR] = Path("eval_robustness")
    scale: Scale = "default"
    """default: 2 episodes x 3 levels x 2 goal modes (minutes on one CPU); paper: 20 x 6 x 2."""
    object: ObjectChoiceArgs = field(default_factory=lambda: ObjectChoice(target_vertices=300))
    """The object type whose model servoes (`--object`: another family or a mesh file instead
    of the `--shape` primitive); meshes of 300 vertices by default."""
    episodes: Annotated[int | None, COUNT] = None
    """Episodes (one object, manipulation point and goal each); default from --scale."""
    sigmas_mm: Annotated[tuple[float, ...] | None, Range(ge=0, le=1000)] = None
    """Axial noise sigma0 (mm at z0) per level; the other knobs below are per level too (one
    value = the same for every level). When none of the five knobs is given: the --scale
    preset; when any is, the knobs not given are zero (no noise of that kind)."""
    dropouts: Annotated[tuple[float, ...] | None, FRACTION] = None
    flying_pixel_probs: Annotated[tuple[float, ...] | None, FRACTION] = None
    extrinsic_rotation_deg: Annotated[tuple[float, ...] | None, Range(ge=0, le=180)] = None
    extrinsic_translation_mm: Annotated[tuple[float, ...] | None, Range(ge=0, le=1000)] = None
    z0_m: Annotated[float, Range(gt=0, le=100)] = 0.5
    goal_modes: tuple[str, ...] = GOAL_MODES
    seed: Annotated[int, SEED] = 515151
    oracle_max_step: Annotated[float, Range(gt=0, le=1)] = 0.03
    """Per-axis step (m) of the oracle policy."""
    servo: ServoConfig = field(default_factory=lambda: ServoConfig(max_steps=10))
    world: WorldConfig = field(default_factory=WorldConfig)
    progress: bool = True


def noise_levels(cfg: RobustnessConfig) -> list[DepthNoiseConfig]:
    """The DepthNoiseConfig of every level: the preset, or the knobs given (others zero)."""
    preset = np.array(scale_preset(SCALES, cfg.scale)["levels"], dtype=float)
    columns = [
        ("sigmas_mm", cfg.sigmas_mm),
        ("dropouts", cfg.dropouts),
        ("flying_pixel_probs", cfg.flying_pixel_probs),
        ("extrinsic_rotation_deg", cfg.extrinsic_rotation_deg),
        ("extrinsic_translation_mm", cfg.extrinsic_translation_mm),
    ]
    custom = any(v is not None for _, v in columns)
    given = [len(v) for _, v in columns if v is not None and len(v) > 1]
    n = max(given) if given else (1 if custom else preset.shape[0])
    table = []
    for k, (name, values) in enumerate(columns):
        if values is not None and len(values) == 0:
            raise ValueError(f"{name}: give at least one value")
        if values is None:
            col = np.zeros(n) if custom else preset[:, k]
        elif len(values) in (1, n):
            col = np.broadcast_to(np.asarray(values, dtype=float), (n,))
        else:
            raise ValueError(f"{name}: give 1 or {n} values (one per level), got {len(values)}")
        table.append(col)
    levels = []
    for s, d, f, r, t in zip(*table, strict=True):
        levels.append(
            DepthNoiseConfig(
                sigma0_mm=float(s),
                z0_m=cfg.z0_m,
                dropout=float(d),
                flying_pixel_prob=float(f),
                extrinsic_rotation_deg=float(r),
                extrinsic_translation_mm=float(t),
            ).validate()
        )
    return levels


def _observe(world: SimWorld, noise: DepthNoise | None) -> np.ndarray:
    world.camera.noise = noise
    return world.observe().cloud


def run_robustness(cfg: RobustnessConfig, policy: Any | None = None) -> dict[str, Any]:
    """Run the sweep and write results.json, results.csv and robustness.png into cfg.out.

    `policy` overrides the checkpoint (tests); `cfg.oracle` uses `ToolTargetOracle` aimed at
    the goal's tool position (simulation only).
    """
    cfg.object.validate()
    for m in cfg.goal_modes:
        if m not in GOAL_MODES:
            raise ValueError(f"goal_modes: {m!r} is not one of {GOAL_MODES}")
    n_episodes = (
        scale_preset(SCALES, cfg.scale)["episodes"] if cfg.episodes is None else cfg.episodes
    )
    if n_episodes < 1:
        raise ValueError(f"episodes: need at least 1, got {n_episodes}")
    levels = noise_levels(cfg)
    check_output_dir(cfg.out)
    if cfg.oracle:
        source = "oracle"
    elif policy is None:
        policy, source = load_servo_policy(cfg.checkpoint, cfg.object.shape, cfg.object.stiffness)
    else:
        source = "injected"
    plan = [
        episode_key(e, li, mode)
        for e in range(n_episodes)
        for li in range(len(levels))
        for mode in cfg.goal_modes
    ]
    with EvaluationRun("evaluate robustness", cfg, cfg.out, plan, progress=cfg.progress) as run:
        world = run.closing(SimWorld(cfg.world))
        robot = SimRobot(world)
        if cfg.oracle:
            policy = ToolTargetOracle(robot, cfg.oracle_max_step)
        oracle = policy if isinstance(policy, ToolTargetOracle) else None
        if oracle is not None:
            oracle.robot = robot
        servo = ShapeServo(policy, robot, SimCamera(world), cfg.servo)
        for e in range(n_episodes):
            if all(run.done(k) for k in plan if k.startswith(f"{e}-")):
                continue
            rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(e,)))
            params = cfg.object.sample(rng)
            world.reset(params, seed=int(rng.integers(2**31)))
            world.camera.noise = None  # the goal is seen through a clean camera
            made = build_goal(world, target_offset_range(params), rng)
            start, goal_state, goal_tool = made.start_state, made.state, made.tool_position
            clean_goal = made.cloud
            if oracle is not None:
                oracle.target = goal_tool
            for li, level in enumerate(levels):
                noise_seed = (cfg.seed * 1_000_003 + e * 1009 + li) % 2**31
                noise = None if level.is_clean else DepthNoise(level, noise_seed)
                for mode in cfg.goal_modes:
                    if run.done(episode_key(e, li, mode)):
                        continue
                    if mode == "noisy" and noise is not None:
                        world.set_state(goal_state)
                        noise.reset(noise_seed)
                        goal = _observe(world, noise)
                    else:
                        goal = clean_goal
                    world.set_state(start)
                    if noise is not None:
                        noise.reset(noise_seed)  # the same extrinsic error as the noisy goal
                    world.camera.noise = noise
                    rec = servo.run(goal)
                    final_true = _observe(world, None)
                    row = {
                        "episode": e,
                        "level": li,
                        "goal_mode": mode,
                        "depth_sigma_mm": level.sigma0_mm,
                        "dropout": level.dropout,
                        **rec.summary(),
                        "final_chamfer_true_mm": chamfer_mm(clean_goal, final_true),
                        "final_chamfer_true_paper": chamfer_paper(clean_goal, final_true),
                        "goal_noise_chamfer_mm": chamfer_mm(clean_goal, goal),
                        "final_tool_error_mm": float(
                            1000 * np.linalg.norm(world.tool_position() - goal_tool)
                        ),
                        "young_pa": params.young,
                        "dims": params.dims,
                    }
                    run.add(
                        episode_key(e, li, mode),
                        row,
                        level=li,
                        final_mm=f"{row['final_chamfer_mm']:.1f}",
                    )
    rows = run.rows
    results = run.results(
        {
            "metric_note": "chamfer_paper: goal->current norm on 1024 FPS points (m); "
            "chamfer_mm: symmetric mean, mm. 'true' = clean render of the final shape vs clean "
            "render of the goal; the others are what the loop measured with its noisy camera.",
            "goal_modes_note": "noisy: goal recorded by the noisy camera (paper: real goals); "
            "clean: goal rendered without noise (paper: simulated goals)",
            "policy": source,
            "shape": cfg.object.shape,
            "stiffness_kpa": cfg.object.stiffness,
            "episodes_per_level": n_episodes,
            "seed": cfg.seed,
            "success_chamfer_paper": cfg.servo.success_chamfer_paper,
            "levels": summarize(rows, levels, cfg.goal_modes, cfg.servo.success_chamfer_paper),
        }
    )
    write_results(cfg.out, results)
    return results


def episode_key(episode: int, level: int, goal_mode: str) -> str:
    """The stored row's name: episode, noise level and goal mode."""
    return f"{episode}-{level}-{goal_mode}"


def summarize(
    rows: list[dict], levels: list[DepthNoiseConfig], modes: tuple[str, ...], threshold: float
) -> list[dict[str, Any]]:
    """One entry per (noise level, goal mode): the level's knobs, success rates, medians."""
    out = []
    for li, level in enumerate(levels):
        for mode in modes:
            sel = [r for r in rows if r["level"] == li and r["goal_mode"] == mode]
            if not sel:
                continue

            def med(k: str, sel: list[dict] = sel) -> float:
                return float(np.median([r[k] for r in sel]))

            out.append(
                {
                    "level": li,
                    "goal_mode": mode,
                    **{
                        k: v
                        for k, v in dataclasses.asdict(level).items()
                        if k not in ("sigma0_mm", "edge_threshold_m", "quantization_mm")
                    },
                    "depth_sigma_mm": level.sigma0_mm,
                    "episodes": len(sel),
                    "success_rate": float(np.mean([r["success"] for r in sel])),
                    "median_final_chamfer_mm": med("final_chamfer_mm"),
                    "median_final_chamfer_paper": med("final_chamfer_paper"),
                    "median_initial_chamfer_mm": med("initial_chamfer_mm"),
                    "success_rate_true": float(
                        np.mean([r["final_chamfer_true_paper"] < threshold for r in sel])
                    ),
                    "median_final_chamfer_true_mm": med("final_chamfer_true_mm"),
                    "median_goal_noise_chamfer_mm": med("goal_noise_chamfer_mm"),
                    "mean_steps": float(np.mean([r["steps"] for r in sel])),
                }
            )
    return out


CSV_FIELDS = (
    "episode",
    "level",
    "goal_mode",
    "depth_sigma_mm",
    "dropout",
    "initial_chamfer_mm",
    "final_chamfer_mm",
    "final_chamfer_paper",
    "final_chamfer_true_mm",
    "final_chamfer_true_paper",
    "goal_noise_chamfer_mm",
    "final_tool_error_mm",
    "steps",
    "stop_reason",
    "success",
)


def write_results(out: Path, results: dict) -> None:
    """results.json, results.csv and robustness.png."""
    write_results_json(out, results)
    write_csv(out / "results.csv", results["episodes"], CSV_FIELDS)
    plot_robustness(results["levels"], out / "robustness.png")


def plot_robustness(levels: list[dict], path: Path) -> Path:
    """Success rate and median final Chamfer against sigma0, one line per goal mode."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for mode, color in (("noisy", "tab:red"), ("clean", "tab:blue")):
        sel = sorted((lv for lv in levels if lv["goal_mode"] == mode), key=lambda v: v["level"])
        if not sel:
            continue
        x = [lv["depth_sigma_mm"] for lv in sel]
        n = sel[0]["episodes"]
        axes[0].plot(x, [lv["success_rate"] for lv in sel], "o-", color=color,
                     label=f"{mode} goals, as measured (n={n})")  # fmt: skip
        axes[0].plot(x, [lv["success_rate_true"] for lv in sel], "s--", color=color,
                     alpha=0.6, label=f"{mode} goals, true shape")  # fmt: skip
        axes[1].plot(x, [lv["median_final_chamfer_mm"] for lv in sel], "o-", color=color,
                     label=f"{mode} goals, as measured")  # fmt: skip
        axes[1].plot(x, [lv["median_final_chamfer_true_mm"] for lv in sel], "s--", color=color,
                     alpha=0.6, label=f"{mode} goals, true shape")  # fmt: skip
    axes[0].set_ylabel("success rate (chamfer_paper < 0.2)")
    axes[0].set_ylim(-0.02, 1.02)
    axes[1].set_ylabel("median final chamfer_mm (1024 pts)")
    for ax in axes:
        ax.set_xlabel("depth noise sigma0 (mm at z0)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(
        "Robustness to simulated depth-sensor noise (dropout, flying pixels and extrinsic error "
        "grow with sigma0)",
        fontsize=10,
    )
    return save_figure(fig, path)
