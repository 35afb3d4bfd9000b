"""Servo your own mesh: write a surface mesh file, simulate it, and servo it to a goal.

    python examples/own_mesh.py [--out DIR] [--steps 4] [--seed 5]

A rounded slab (8 x 12 x 2.5 cm) is written as an STL with trimesh; the simulator repairs and
tetrahedralizes it (TetGen), pins the lowest 15 % of its extent along y, and the shipped
generalist DeformerNet servos it to a goal made by moving one of its points.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import trimesh

import deformernet
from deformernet.control.servo import ServoConfig, ShapeServo
from deformernet.models.zoo import resolve_checkpoint
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.goals import build_goal
from deformernet.sim.objects import ObjectChoice, ObjectOptions, target_offset_range
from deformernet.sim.world import SimWorld


def write_mesh(path: Path) -> Path:
    """A closed surface in metres: a box with its edges rounded by subdividing and smoothing."""
    mesh = trimesh.creation.box(extents=(0.08, 0.12, 0.025)).subdivide().subdivide()
    trimesh.smoothing.filter_taubin(mesh, iterations=5)
    mesh.export(path)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="where the mesh goes (default: temp)")
    ap.add_argument("--steps", type=int, default=4, help="most servo steps")
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()

    folder = args.out or Path(tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    mesh = write_mesh(folder / "slab.stl")
    options = ObjectOptions(object=str(mesh), fixed="y<15%", mesh_units="m")
    choice = ObjectChoice(stiffness=5, target_vertices=300, obj=options)  # 5 kPa
    choice.validate()
    rng = np.random.default_rng(args.seed)
    spec = choice.sample(rng)
    world = SimWorld()
    world.reset(spec, seed=args.seed)
    print(f"{mesh}: {len(world.scene.mesh.vertices)} vertices after tetrahedralization")
    goal = build_goal(world, target_offset_range(spec), rng)
    policy = deformernet.load_policy(resolve_checkpoint(None, "box", 5))
    servo = ShapeServo(policy, SimRobot(world), SimCamera(world), ServoConfig(max_steps=args.steps))
    s = servo.run(goal.cloud).summary()
    print(
        f"chamfer {s['initial_chamfer_mm']:.2f} -> {s['final_chamfer_mm']:.2f} mm "
        f"in {s['steps']} steps ({s['stop_reason']})"
    )
    world.close()


if __name__ == "__main__":
    main()
