"""Servo-step cost split into its parts, and seconds per episode, with the shipped box model.

Prints one JSON object: {"step_ms": {"render", "cloud", "fps", "network", "controller",
"physics"}, "episode_s", ...}. Goal on a 2-core CPU: <= 30 ms per step for everything but physics.
"""

from __future__ import annotations

import json
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from deformernet.control.servo import ServoConfig, ShapeServo  # noqa: E402
from deformernet.evaluation.episodes import goal_episodes  # noqa: E402
from deformernet.geometry import resample_cloud  # noqa: E402
from deformernet.models.policy import load_policy  # noqa: E402
from deformernet.models.zoo import resolve_checkpoint  # noqa: E402
from deformernet.robots.sim import SimCamera, SimRobot  # noqa: E402
from deformernet.sim.world import SimWorld  # noqa: E402


def timed(fn, n: int = 20) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1000


def main() -> None:
    policy = load_policy(resolve_checkpoint(None, "box", 5))
    world = SimWorld()
    ep = next(goal_episodes(world, "box", 5, True, 1, 1, seed=99))
    policy.set_goal(ep.goal_cloud)
    d = world.data
    render = timed(lambda: world.camera.render_depth_and_segmentation(d))
    capture = timed(lambda: world.camera.capture(d))
    raw = world.camera.capture(d).cloud
    fps = timed(lambda: resample_cloud(raw, 1024))
    cloud = resample_cloud(raw, 1024)
    network = timed(lambda: policy.predict(cloud))

    world.set_state(ep.start_state)
    world.timing = {"controller_s": 0.0, "physics_s": 0.0}
    servo = ShapeServo(policy, SimRobot(world), SimCamera(world), ServoConfig(max_steps=10))
    t = time.perf_counter()
    rec = servo.run(ep.goal_cloud)
    episode_s = time.perf_counter() - t
    steps = max(rec.steps, 1)
    step_ms = {
        "render": round(render, 2),
        "cloud": round(capture - render, 2),
        "fps": round(fps, 2),
        "network": round(network, 2),
        "controller": round(world.timing["controller_s"] / steps * 1000, 2),
        "physics": round(world.timing["physics_s"] / steps * 1000, 2),
    }
    world.close()
    print(
        json.dumps(
            {
                "step_ms": step_ms,
                "step_ms_without_physics": round(
                    sum(v for k, v in step_ms.items() if k != "physics"), 2
                ),
                "episode_s": round(episode_s, 2),
                "episode_steps": rec.steps,
                "episode_chamfer_mm": [round(rec.chamfer_mm[0], 2), round(rec.chamfer_mm[-1], 2)],
                "threads": torch.get_num_threads(),
                "note": "controller and physics are per servo step (each executes one action: "
                "up to 1.5 s of motion plus a 0.5 s hold at 5 ms steps)",
            }
        )
    )


if __name__ == "__main__":
    main()
