"""Simulator speed: CPU seconds per "move 8 cm and settle" per primitive, ms per observation.

Prints one JSON object. Targets on a 2-core machine: <= 3 s per trajectory, <= 15 ms per
observation (render + segment + cloud + FPS).
"""

from __future__ import annotations

import json
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from deformernet.geometry import resample_cloud  # noqa: E402
from deformernet.sim.objects import SHAPES, sample_object  # noqa: E402
from deformernet.sim.world import SimWorld  # noqa: E402


def main() -> None:
    world = SimWorld()
    traj, verts, obs_ms, parts = {}, {}, [], {"render_ms": [], "fps_ms": []}
    for shape in SHAPES:
        rng = np.random.default_rng(0)
        params = sample_object(shape, 5, True, rng)
        world.reset(params, seed=0)
        verts[shape] = int(len(world.scene.mesh.vertices))
        world.grasp(world.sample_manipulation_point(rng))
        direction = np.array([0.0, 0.5, 1.0]) / np.linalg.norm([0.0, 0.5, 1.0])
        t = time.process_time()
        world.move_tool(0.08 * direction)  # move 8 cm, then hold (settle) 0.5 s
        traj[shape] = round(time.process_time() - t, 3)
        for _ in range(3):
            world.observe()  # warm-up
        n = 20
        t = time.perf_counter()
        for _ in range(n):
            world.observe()
        obs_ms.append((time.perf_counter() - t) / n * 1000)
        t = time.perf_counter()
        for _ in range(n):
            frame = world.camera.capture(world.data)
        parts["render_ms"].append((time.perf_counter() - t) / n * 1000)
        t = time.perf_counter()
        for _ in range(n):
            resample_cloud(frame.cloud, 1024)
        parts["fps_ms"].append((time.perf_counter() - t) / n * 1000)
    world.close()
    print(
        json.dumps(
            {
                "trajectory_cpu_s": traj,
                "observation_ms": round(float(np.mean(obs_ms)), 2),
                "observation_parts_ms": {k: round(float(np.mean(v)), 2) for k, v in parts.items()},
                "vertices": verts,
                "move": "8 cm at <= 0.1 m/s through the resolved-rate controller, then 0.5 s hold",
                "timestep_s": world.config.scene.sim.timestep,
                "camera": [world.config.scene.camera.width, world.config.scene.camera.height],
            }
        )
    )


if __name__ == "__main__":
    main()
