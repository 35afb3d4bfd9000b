"""Simulator speed: CPU seconds per "move 8 cm and settle" per primitive and per new object
family (ellipsoid, capsule, blob), ms per observation.

Prints one JSON object. Targets on a 2-core machine: <= 3 s per trajectory, <= 10 ms per
observation (render + segment + cloud + FPS).
`observation_parts_ms.fps_ms` is the repo's FPS (the exact blocked kernel when numba is
installed, see `geometry.sampling`), `fps_ms_open3d` open3d's own FPS on the same clouds,
alternated call by call with it; `observation_ms_open3d_fps` = the observation with open3d's
FPS in its place, `fps_vs_open3d` their ratio, `fps_equals_open3d` whether every sample was
identical (points and order).
`machine`: the CPU and its measured rates (`benchmarks/_machine.py`).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from _machine import machine  # noqa: E402
from _report import add_out_option, emit  # noqa: E402
from deformernet.geometry import resample_cloud  # noqa: E402
from deformernet.sim.objects import NEW_FAMILIES, SHAPES, sample_object  # noqa: E402
from deformernet.sim.world import SimWorld  # noqa: E402


def _open3d_resample(cloud: np.ndarray, n: int) -> np.ndarray:
    """open3d's FPS itself (what `resample_cloud` reproduces), for the same-run comparison."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
    return np.asarray(pcd.farthest_point_down_sample(n, 0).points, dtype=np.float32)


def family_trajectories(world: SimWorld) -> tuple[dict[str, float], dict[str, int]]:
    """CPU seconds of the same 8 cm move (then 0.5 s hold) for the new object families, and
    their vertex counts; target <= 3 s each like the primitives."""
    traj, verts = {}, {}
    direction = np.array([0.0, 0.5, 1.0]) / np.linalg.norm([0.0, 0.5, 1.0])
    for family in NEW_FAMILIES:
        rng = np.random.default_rng(0)
        world.reset(sample_object(family, 5, True, rng), seed=0)
        verts[family] = int(len(world.scene.mesh.vertices))
        world.grasp(world.sample_manipulation_point(rng))
        t = time.process_time()
        world.move_tool(0.08 * direction)
        traj[family] = round(time.process_time() - t, 3)
    return traj, verts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_out_option(ap, "sim")
    args = ap.parse_args()
    host = machine()
    world = SimWorld()
    traj, verts, obs_ms, parts = {}, {}, [], {"render_ms": [], "fps_ms": [], "fps_ms_open3d": []}
    fps_equal = True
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
            _ = world.observe().cloud  # warm-up
        n = 20
        t = time.perf_counter()
        for _ in range(n):
            _ = world.observe().cloud  # the FPS cloud is sampled on first access
        obs_ms.append((time.perf_counter() - t) / n * 1000)
        t = time.perf_counter()
        for _ in range(n):
            frame = world.camera.capture(world.data)
        parts["render_ms"].append((time.perf_counter() - t) / n * 1000)
        cloud = frame.cloud
        fps_equal &= bool(
            np.array_equal(resample_cloud(cloud, 1024), _open3d_resample(cloud, 1024))
        )
        new_s, o3d_s = [], []
        for _ in range(n):  # alternated, so both see the same load
            t = time.perf_counter()
            resample_cloud(cloud, 1024)
            new_s.append(time.perf_counter() - t)
            t = time.perf_counter()
            _open3d_resample(cloud, 1024)
            o3d_s.append(time.perf_counter() - t)
        parts["fps_ms"].append(float(np.mean(new_s)) * 1000)
        parts["fps_ms_open3d"].append(float(np.mean(o3d_s)) * 1000)
    family_traj, family_verts = family_trajectories(world)
    world.close()
    emit(
        {
            "trajectory_cpu_s": {**traj, **family_traj},
            "observation_ms": round(float(np.mean(obs_ms)), 2),
            "observation_parts_ms": {k: round(float(np.mean(v)), 2) for k, v in parts.items()},
            "observation_ms_open3d_fps": round(
                float(np.mean(obs_ms) - np.mean(parts["fps_ms"]) + np.mean(parts["fps_ms_open3d"])),
                2,
            ),
            "fps_vs_open3d": round(
                float(np.mean(parts["fps_ms_open3d"]) / np.mean(parts["fps_ms"])), 3
            ),
            "fps_equals_open3d": fps_equal,
            "load_average": [round(x, 2) for x in os.getloadavg()],
            "machine": host,
            "vertices": {**verts, **family_verts},
            "move": "8 cm at <= 0.1 m/s through the resolved-rate controller, then 0.5 s hold",
            "timestep_s": world.config.scene.sim.timestep,
            "camera": [world.config.scene.camera.width, world.config.scene.camera.height],
        },
        args.out,
    )


if __name__ == "__main__":
    main()
