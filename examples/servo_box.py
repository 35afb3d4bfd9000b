"""Servo a sampled box to a goal shape with the shipped generalist DeformerNet.

    python examples/servo_box.py [--goals 1] [--steps 4] [--seed 1]

A box (5 kPa, inside the training range) is sampled; each goal is the shape the box takes when
a random point of it is moved to a random target. The closed loop then sees only the camera's
partial-view clouds and moves the grasped point until the cloud matches the goal's.
"""

from __future__ import annotations

import argparse

import numpy as np

import deformernet
from deformernet.control.servo import ServoConfig, ShapeServo
from deformernet.models.zoo import resolve_checkpoint
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.goals import build_goal
from deformernet.sim.objects import ObjectChoice, target_offset_range
from deformernet.sim.world import SimWorld


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goals", type=int, default=1)
    ap.add_argument("--steps", type=int, default=4, help="most servo steps per goal")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    world = SimWorld()
    box = ObjectChoice(shape="box", stiffness=5, target_vertices=300).sample(rng)
    world.reset(box, seed=args.seed)
    rest = world.get_state()
    policy = deformernet.load_policy(resolve_checkpoint(None, "box", 5))  # the generalist
    servo = ShapeServo(policy, SimRobot(world), SimCamera(world), ServoConfig(max_steps=args.steps))
    for k in range(args.goals):
        world.set_state(rest)
        goal = build_goal(world, target_offset_range(box), rng)  # grasped at the goal's point
        rec = servo.run(goal.cloud)
        s = rec.summary()
        print(
            f"goal {k}: chamfer {s['initial_chamfer_mm']:.2f} -> {s['final_chamfer_mm']:.2f} mm "
            f"in {s['steps']} steps ({s['stop_reason']})"
        )
    world.close()


if __name__ == "__main__":
    main()
