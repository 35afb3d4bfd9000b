"""Servo-step cost split into its parts, and seconds per episode, with the shipped box model.

Prints one JSON object: {"step_ms": {"capture" (render, segment, unproject), "fps", "network",
"controller", "physics"}, "episode_s", ...}, from one seeded episode with the default world
plus `hold_until_still`. OpenMP's wait policy is the environment's (reported as
`omp_wait_policy`): unset, as `deformernet` commands run, libgomp's threads spin briefly
between operations, which the batch-1 network needs (benchmarks/model.py measures both).
Goal on a 2-core CPU: <= 30 ms per step for everything but physics, controller <= 5 ms.
`machine`: the CPU and its rates measured in this run (`benchmarks/_machine.py`).

    python benchmarks/servo.py [--steps 6] [--compile]
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from _machine import machine
from _report import add_out_option, emit
from _timing import median_ms
from deformernet.control.servo import ServoConfig, ShapeServo
from deformernet.evaluation.episodes import goal_episodes
from deformernet.geometry import resample_cloud
from deformernet.models.policy import load_policy
from deformernet.models.zoo import resolve_checkpoint
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.world import SimWorld, WorldConfig


def timed(fn, n: int = 20) -> float:  # type: ignore[no-untyped-def]
    """Median ms of `n` calls after one warm-up."""
    return median_ms(fn, n)


def measure(steps: int, policy, seed: int) -> dict:  # type: ignore[no-untyped-def]
    """The step costs and the episode."""
    cfg = WorldConfig(hold_until_still=True)
    world = SimWorld(cfg)
    ep = next(goal_episodes(world, "box", 5, True, 1, 1, seed=seed))
    policy.set_goal(ep.goal_cloud)
    d = world.data
    render = timed(lambda: world.camera.render_depth_and_segmentation(d))
    capture = timed(lambda: world.camera.capture(d))  # render + unproject
    raw = world.camera.capture(d).cloud
    fps = timed(lambda: resample_cloud(raw, 1024))
    cloud = resample_cloud(raw, 1024)
    network = timed(lambda: policy.predict(cloud))

    world.set_state(ep.start_state)
    world.timing = {"controller_s": 0.0, "physics_s": 0.0}
    # Every step runs (no early stop): `steps` actions.
    scfg = ServoConfig(max_steps=steps, success_chamfer_paper=0.0, min_action=0.0, patience=steps)
    servo = ShapeServo(policy, SimRobot(world), SimCamera(world), scfg)
    t = time.perf_counter()
    rec = servo.run(ep.goal_cloud)
    episode_s = time.perf_counter() - t
    n = max(rec.steps, 1)
    step_ms = {
        "capture": round(capture, 2),
        "fps": round(fps, 2),
        "network": round(network, 2),
        "controller": round(world.timing["controller_s"] / n * 1000, 2),
        "physics": round(world.timing["physics_s"] / n * 1000, 2),
    }
    world.close()
    return {
        "step_ms": step_ms,
        "step_ms_without_physics": round(sum(v for k, v in step_ms.items() if k != "physics"), 2),
        "render_only_ms": round(render, 2),
        "episode_s": round(episode_s, 2),
        "episode_steps": rec.steps,
        "episode_chamfer_mm": [round(rec.chamfer_mm[0], 2), round(rec.chamfer_mm[-1], 2)],
        "world": {"hold_until_still": cfg.hold_until_still},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=6, help="servo steps per episode")
    ap.add_argument("--seed", type=int, default=99)
    ap.add_argument("--compile", action="store_true", help="torch.compile the encoder (slow)")
    add_out_option(ap, "servo")
    args = ap.parse_args()
    load = os.getloadavg()
    host = machine()
    policy = load_policy(resolve_checkpoint(None, "box", 5))
    compile_note = None
    if args.compile:
        compile_note = policy.model.enable_compile()  # None, or why it runs eagerly
    new = measure(args.steps, policy, args.seed)
    compiled = policy.model.encoder.compiled
    emit(
        {
            **new,
            "compiled": bool(compiled and compiled.active),
            "compile_s": round(compiled.compile_seconds, 1) if compiled else None,
            "compile_fallback": compile_note,
            "threads": torch.get_num_threads(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY") or "unset (libgomp default)",
            "load_average_before": [round(x, 2) for x in load],
            "machine": host,
            "note": "controller and physics are per servo step (each executes one action: "
            "up to 1.5 s of motion plus a hold of at most 0.5 s at 5 ms steps)",
        },
        args.out,
    )


if __name__ == "__main__":
    main()
