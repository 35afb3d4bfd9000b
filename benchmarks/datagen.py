"""Data-generation throughput: trajectories per CPU-hour at the default mesh, 1 vs 2 workers.

Runs the same small workload (default 4 pairs x 3 targets, ~500-vertex meshes) into fresh
temporary folders with `hold_until_still`: in-process and with two spawned workers. Prints ONE
JSON object, with the data statistics of the run. CPU
time counts this process and its (joined) worker processes. On a machine shared with other
jobs the wall-clock numbers (and so the speed-up) depend on the load, which is reported as
`load_average_before`.
`machine`: the CPU and its rates measured in this run (`benchmarks/_machine.py`).

    python benchmarks/datagen.py [--pairs 4] [--targets 3] [--target-vertices 500]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from _machine import machine  # noqa: E402
from _report import add_out_option, emit  # noqa: E402
from deformernet.data.config import GenerateConfig  # noqa: E402
from deformernet.data.generate import run_generate  # noqa: E402
from deformernet.sim.objects import ObjectChoice  # noqa: E402
from deformernet.sim.world import WorldConfig  # noqa: E402

FAST_WORLD = WorldConfig(hold_until_still=True)
"""`--world.hold-until-still`: the hold ends once the object is at rest."""


def _cpu() -> float:
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def _run(root: Path, workers: int, args: argparse.Namespace, world: WorldConfig) -> dict:
    cfg = GenerateConfig(
        world=world,
        out=root,
        object=ObjectChoice(
            shape=args.shape, stiffness=args.stiffness, target_vertices=args.target_vertices
        ),
        pairs=args.pairs,
        targets=args.targets,
        workers=workers,
        seed=args.seed,
        progress=False,
    )
    cpu0, wall0 = _cpu(), time.perf_counter()
    run_generate(cfg)
    wall, cpu = time.perf_counter() - wall0, _cpu() - cpu0
    meta = json.loads((root / "meta.json").read_text())
    size = sum(p.stat().st_size for p in (root / "chunks").iterdir())
    return {"wall": wall, "cpu": cpu, "meta": meta, "bytes": size}


def _same_clouds(a: Path, b: Path) -> bool:
    """The 1- and 2-worker runs must produce identical clouds and tool positions."""
    import h5py
    import numpy as np

    names = sorted(p.name for p in (a / "chunks").iterdir())
    if names != sorted(p.name for p in (b / "chunks").iterdir()):
        return False
    for name in names:
        with h5py.File(a / "chunks" / name) as fa, h5py.File(b / "chunks" / name) as fb:
            for key in ("checkpoints/cloud", "checkpoints/tool_position"):
                if not np.array_equal(fa[key][()], fb[key][()]):
                    return False
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--targets", type=int, default=3)
    ap.add_argument("--target-vertices", type=int, default=500)
    ap.add_argument("--shape", default="box")
    ap.add_argument("--stiffness", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    add_out_option(ap, "datagen")
    args = ap.parse_args()
    load = os.getloadavg()
    host = machine()
    tmp = Path(tempfile.mkdtemp(prefix="datagen_bench_"))
    try:
        one = _run(tmp / "w1", 1, args, FAST_WORLD)
        two = _run(tmp / "w2", 2, args, FAST_WORLD)
        same = _same_clouds(tmp / "w1", tmp / "w2")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = one["meta"]["counts"]["trajectories"]
    sim_cpu = one["meta"]["compute_seconds_total"]
    per_wall_2 = n / two["wall"] * 3600

    def stats(run: dict) -> dict:
        lab = run["meta"]["label_stats"]
        return {
            "reached_fraction": run["meta"]["counts"]["reached_fraction"],
            "checkpoints_per_trajectory": round(
                run["meta"]["counts"]["checkpoints_per_trajectory"]["mean"], 3
            ),
            "training_pairs": lab.get("pairs", 0),
            "label_mean_m": [round(x, 5) for x in lab.get("mean", [])],
            "label_std_m": [round(x, 5) for x in lab.get("std", [])],
            "label_magnitude_mean_m": round(lab.get("magnitude_mean", 0.0), 5),
        }

    out = {
        "world": "hold_until_still=True",
        "trajectories_per_cpu_hour": round(n / one["cpu"] * 3600, 1),
        "speedup_2_workers": round(one["wall"] / two["wall"], 3),
        "trajectories_per_wall_hour_1_worker": round(n / one["wall"] * 3600, 1),
        "trajectories_per_wall_hour_2_workers": round(per_wall_2, 1),
        "projected_hours_3000_trajectories_2_workers": round(3000 / per_wall_2, 3),
        "goal_3000_in_1h_on_2_cores_met": bool(3000 / per_wall_2 <= 1.0),
        "data_statistics": stats(one),
        "cpu_seconds_per_trajectory": round(one["cpu"] / n, 3),
        "sim_cpu_seconds_per_trajectory": round(sim_cpu / n, 3),
        "cpu_seconds_2_workers_total": round(two["cpu"], 1),
        "wall_seconds": {"1_worker": round(one["wall"], 2), "2_workers": round(two["wall"], 2)},
        "trajectories": n,
        "pairs": args.pairs,
        "targets_per_pair": args.targets,
        "shape": args.shape,
        "stiffness_kpa": args.stiffness,
        "target_vertices": args.target_vertices,
        "checkpoints_per_trajectory": round(
            one["meta"]["counts"]["checkpoints_per_trajectory"]["mean"], 2
        ),
        "reached_fraction": one["meta"]["counts"]["reached_fraction"],
        "failures": one["meta"]["counts"]["failures"] + two["meta"]["counts"]["failures"],
        "bytes_per_trajectory": int(one["bytes"] / n),
        "projected_gb_3000_trajectories": round(one["bytes"] / n * 3000 / 1e9, 3),
        "same_data_1_and_2_workers": same,
        "load_average_before": [round(x, 2) for x in load],
        "machine": host,
        "threads": {
            "workers": [1, 2],
            "per_worker": "1 (MuJoCo stepping is single-threaded)",
            "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY"),
            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
        },
        "python": sys.version.split()[0],
    }
    emit(out, args.out)


if __name__ == "__main__":
    main()
