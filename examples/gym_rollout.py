"""A Gymnasium rollout of `deformernet/ShapeServo-v0`, driven by the shipped DeformerNet.

    python examples/gym_rollout.py [--episodes 1] [--steps 4] [--seed 1]

Importing `deformernet.envs` registers the environments. Each observation holds the current cloud,
the goal cloud and the tool position; the action is the tool's displacement in metres.
"""

from __future__ import annotations

import argparse

import gymnasium as gym

import deformernet.envs  # noqa: F401  (registers the environments)
from deformernet.models.zoo import resolve_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--steps", type=int, default=4, help="most steps per episode")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    env = gym.make(
        "deformernet/ShapeServo-v0", shape="box", target_vertices=300, max_steps=args.steps
    )
    policy = deformernet.load_policy(resolve_checkpoint(None, "box", 5))
    for episode in range(args.episodes):
        obs, info = env.reset(seed=args.seed + episode)
        policy.set_goal(obs["goal"])  # the goal is fixed for the episode: encode it once
        print(f"episode {episode}: start chamfer_paper {info['chamfer_paper']:.3f}")
        terminated = truncated = False
        while not (terminated or truncated):
            action = policy.predict(obs["cloud"])
            obs, reward, terminated, truncated, info = env.step(action)
            print(f"  reward {reward:.3f}, chamfer {info['chamfer_mm']:.2f} mm")
        print(f"  success: {info['is_success']}")
    env.close()


if __name__ == "__main__":
    main()
