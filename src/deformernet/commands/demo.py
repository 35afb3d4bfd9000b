"""`deformernet demo` (what `make demo` runs): servo a sampled object to a few unseen goal shapes
with a shipped model, print a table and write `demo_out/`."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import imageio.v3 as iio
import numpy as np
from tqdm import tqdm

from deformernet.commands.video import record_episode, write_animation
from deformernet.config import (
    OUT_DIR,
    SEED,
    Range,
    atomic_write_text,
    check_output_dir,
    parse_command,
    save_resolved_config,
)
from deformernet.control.config import GraspArgs, GraspChoice, Regrasp, RegraspArgs
from deformernet.control.servo import ServoConfig, ShapeServo
from deformernet.evaluation.episodes import goal_episodes, servo_with_regrasps
from deformernet.evaluation.view import ViewOptions, check_view_options, make_viewer
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.objects import ObjectChoice, ObjectChoiceArgs
from deformernet.sim.world import SimWorld, WorldConfig


@dataclass
class DemoConfig(ViewOptions):
    """Servo one object to a few goal shapes it has never seen, with a shipped DeformerNet."""

    object: ObjectChoiceArgs = field(default_factory=ObjectChoice)
    """The object type whose model servoes (`--shape`, `--stiffness`); `--object`: another
    family or a mesh file to servo with that model; `--no-inside`: sizes outside the training
    ranges."""
    goals: Annotated[int, Range(ge=1, le=100_000)] = 3
    seed: Annotated[int, SEED] = 2026
    checkpoint: Path | None = None
    """Model folder; default: the model shipped for the object type."""
    out: Annotated[Path, OUT_DIR] = Path("demo_out")
    grasp: GraspArgs = field(default_factory=GraspChoice)
    """Where the tool grasps (`--mp-method`, default auto: never the oracle) and its models."""
    servo: ServoConfig = field(default_factory=lambda: ServoConfig(max_steps=10))
    regrasp: RegraspArgs = field(default_factory=Regrasp)
    """After a miss: `--regrasps`, `--regrasp-radius-mm`, `--regrasp-above`,
    `--return-to-best` (as `evaluate generalization`)."""
    world: WorldConfig = field(default_factory=WorldConfig)


def run_demo(cfg: DemoConfig, policy: object | None = None) -> dict:
    cfg.object.validate()
    cfg.regrasp.validate()
    if cfg.goals < 1:
        raise ValueError(f"goals: need at least 1, got {cfg.goals}")
    check_output_dir(cfg.out)
    check_view_options(cfg)
    source = "injected"
    if policy is None:
        from deformernet.models.policy import load_policy
        from deformernet.models.zoo import resolve_checkpoint

        path = resolve_checkpoint(cfg.checkpoint, cfg.object.shape, cfg.object.stiffness)
        policy, source = load_policy(path), str(path)
    from deformernet.control.manipulation_point import resolve_grasp  # torch: lazy

    selector, _, mp_note = resolve_grasp(
        cfg.grasp,
        cfg.object.shape,
        cfg.object.stiffness,
        cfg.seed,
        generic=cfg.object.obj.object is not None,
    )
    cfg.out.mkdir(parents=True, exist_ok=True)
    save_resolved_config(cfg.out, cfg)
    world = SimWorld(cfg.world)
    viewer = make_viewer(cfg, "demo")
    servo = ShapeServo(policy, SimRobot(world), SimCamera(world), cfg.servo, observer=viewer)
    rows = []
    t0 = time.perf_counter()
    episodes = goal_episodes(
        world,
        cfg.object.shape,
        cfg.object.stiffness,
        cfg.object.inside,
        1,
        cfg.goals,
        cfg.seed,
        cfg.object.target_vertices,
        mp_selector=selector,
        objects=cfg.object.obj,
    )
    for k, ep in enumerate(tqdm(episodes, total=cfg.goals, desc="goals", unit="goal")):
        frames: list[np.ndarray] = []

        def attempt(ep=ep, frames=frames):  # one servo run, its frames kept for the pictures
            rec, shots = record_episode(world, servo, ep.goal_cloud)
            frames.extend(shots)
            return rec

        records = servo_with_regrasps(
            world,
            attempt,
            ep,
            selector,
            cfg.regrasp,
            float(cfg.servo.success_chamfer_paper),
        ).records
        rec = records[-1]
        if k == 0:
            write_animation(frames + frames[-1:] * 2, cfg.out / "episode.gif", 2.0)
        s = {**rec.summary(), "initial_chamfer_paper": records[0].chamfer_paper[0]}
        s["initial_chamfer_mm"] = records[0].chamfer_mm[0]
        s["steps"] = sum(r.steps for r in records)
        s["seconds"] = sum(r.seconds for r in records)
        iio.imwrite(
            cfg.out / f"goal_{k}_before_after.png",
            np.concatenate([frames[0], frames[-1]], axis=1),
        )
        rows.append(
            {
                "goal": k,
                **s,
                "mp_method": ep.mp_method,
                "manipulation_point": ep.manipulation_point.tolist(),
                "grasp_point": ep.grasp_point.tolist(),
                "mp_error_mm": ep.mp_error_mm,
                "grasp_attempts": len(records),
            }
        )
    world.close()
    if viewer is not None:
        viewer.close()
    result = {
        "shape": cfg.object.shape,
        "stiffness_kpa": cfg.object.stiffness,
        "checkpoint": source,
        "manipulation_point": mp_note,
        "metric_note": "chamfer_mm symmetric mean (mm); chamfer_paper goal->current norm (m), "
        "1024 FPS points",
        "goals": rows,
        "wall_seconds": time.perf_counter() - t0,
    }
    atomic_write_text(cfg.out / "results.json", json.dumps(result, indent=2) + "\n")
    return result


def format_table(result: dict) -> str:
    head = (
        f"{'goal':>4} {'initial mm':>10} {'final mm':>9} {'initial paper':>13} "
        f"{'final paper':>11} {'grasp error mm':>14} {'grasps':>6} {'steps':>5} "
        f"{'seconds':>7}  stop"
    )
    lines = [head, "-" * len(head)]
    for r in result["goals"]:
        lines.append(
            f"{r['goal']:>4} {r['initial_chamfer_mm']:>10.2f} {r['final_chamfer_mm']:>9.2f} "
            f"{r['initial_chamfer_paper']:>13.3f} {r['final_chamfer_paper']:>11.3f} "
            f"{r.get('mp_error_mm', 0.0):>14.1f} {r.get('grasp_attempts', 1):>6} {r['steps']:>5} "
            f"{r['seconds']:>7.1f}  "
            f"{r['stop_reason']}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    cfg = parse_command(DemoConfig, argv, "demo")
    res = run_demo(cfg)
    print(f"{cfg.object.shape} {cfg.object.stiffness} kPa, model {res['checkpoint']}")
    print(f"manipulation point: {res['manipulation_point']}")
    print(format_table(res))
    print(f"wrote {cfg.out}/: episode.gif, goal_*_before_after.png, results.json")
