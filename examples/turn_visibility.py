"""How much of a tool turn can the camera see? Same grasp and move, with and without a turn.

    python examples/turn_visibility.py [--degrees 0 30 60] [--grasp-vertices 6] [--objects 9]

For each object (box, cylinder, hemisphere in turn, 5 kPa, inside the training sizes) a point
is grasped and the tool moved by one drawn offset twice: once turning the tool by A degrees
about a random axis, once without a turn (both by the pose controller, so the two moves differ
only in the turn). The chamfer_paper between the two observed goal clouds says how far a
translation-only controller that hit the offset exactly would still be from the turned goal.
At 0 degrees it is the floor: sensor noise and controller spread alone. A turn well above the
floor changes the shape enough for a rotation head to learn and for a servo tolerance to care.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from deformernet.geometry import chamfer_paper
from deformernet.sim.goals import build_goal
from deformernet.sim.objects import sample_object, target_offset_range
from deformernet.sim.scene import SimConfig
from deformernet.sim.world import SimWorld, WorldConfig

SHAPES = ("box", "cylinder", "hemisphere")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--degrees", type=float, nargs="+", default=[0.0, 30.0, 60.0])
    ap.add_argument("--grasp-vertices", type=int, default=6, help="vertices the grasp holds")
    ap.add_argument("--objects", type=int, default=9)
    ap.add_argument("--target-vertices", type=int, default=500)
    ap.add_argument("--seed", type=int, default=100)
    args = ap.parse_args()
    if args.objects < 1 or args.grasp_vertices < 6 or any(not 0 <= d <= 180 for d in args.degrees):
        ap.error("--objects >= 1, --grasp-vertices >= 6 (a turn needs 6), --degrees in [0, 180]")
    world_cfg = WorldConfig(full_tool_pose=True)
    sim = replace(SimConfig(), grasp_min_vertices=args.grasp_vertices)
    world = SimWorld(replace(world_cfg, scene=replace(world_cfg.scene, sim=sim)))
    found: dict[float, list[float]] = {d: [] for d in args.degrees}
    try:
        for i in range(args.objects):
            rng = np.random.default_rng(args.seed + i)
            shape = SHAPES[i % len(SHAPES)]
            params = sample_object(shape, 5, True, rng, target_vertices=args.target_vertices)
            world.reset(params)
            world.grasp(world.sample_manipulation_point(rng))
            start = world.get_state()
            offsets = target_offset_range(params)
            for deg in args.degrees:
                axis = rng.normal(size=3)
                turn = np.radians(deg) * axis / np.linalg.norm(axis)
                draw = args.seed * 1000 + i  # the same offset for both goals
                turned = build_goal(
                    world, offsets, np.random.default_rng(draw), start_state=start,
                    turn=lambda turn=turn: turn,
                )  # fmt: skip
                still = build_goal(
                    world, offsets, np.random.default_rng(draw), start_state=start,
                    turn=lambda: np.zeros(3),
                )  # fmt: skip
                found[deg].append(chamfer_paper(turned.cloud, still.cloud))
                print(f"{shape} {deg:g} deg: chamfer_paper {found[deg][-1]:.3f}", flush=True)
    finally:
        world.close()
    for deg, values in found.items():
        print(
            f"turn {deg:g} deg: median chamfer_paper {np.median(values):.3f}, "
            f"max {np.max(values):.3f} (turned vs not, {len(values)} objects)"
        )


if __name__ == "__main__":
    main()
