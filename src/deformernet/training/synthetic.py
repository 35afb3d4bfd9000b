"""A deterministic synthetic pair dataset for smoke tests and benchmarks (not for real models).

Each item mimics a DeformerNet training pair: a partial view (top face and one side) of a box
fixed at one end, and the same object after the grasped free end moved by `dx`. The motion is a
smooth cantilever-like field, displacement(p) = w(p) * dx with w rising from 0 at the fixed end
to 1 at the free end, so `dx` is the displacement of the free end: a learnable function of the
two clouds. The goal's points are shuffled, as real observations share no correspondences.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset


class SyntheticPairDataset(Dataset):
    """`n` pairs `{"cloud": (P, 3), "goal": (P, 3), "dx": (3,)}`, float32, metres.

    Item `i` depends only on `(seed, i)`, so any subset, order or worker split gives the same
    data. `max_dx` bounds each displacement component (metres).
    """

    def __init__(self, n: int, seed: int = 0, num_points: int = 1024, max_dx: float = 0.05) -> None:
        if n < 1:
            raise ValueError(f"n: must be >= 1, got {n}")
        self.n = int(n)
        self.seed = int(seed)
        self.num_points = int(num_points)
        self.max_dx = float(max_dx)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < self.n:
            raise IndexError(f"index {index} out of range for {self.n} pairs")
        rng = np.random.default_rng([self.seed, int(index)])
        width, length, height = rng.uniform([0.07, 0.10, 0.028], [0.14, 0.21, 0.042])
        origin = np.array([0.0, -0.46, 0.01]) + rng.uniform(-0.03, 0.03, 3) * [1, 1, 0]
        p = self.num_points
        n_top = int(round(0.7 * p))
        top = np.column_stack(
            [
                rng.uniform(-width / 2, width / 2, n_top),
                rng.uniform(0.0, length, n_top),
                np.full(n_top, height),
            ]
        )
        side = np.column_stack(
            [
                np.full(p - n_top, width / 2),
                rng.uniform(0.0, length, p - n_top),
                rng.uniform(0.0, height, p - n_top),
            ]
        )
        local = np.concatenate([top, side])
        dx = rng.uniform(-self.max_dx, self.max_dx, 3)
        # Fixed at y = 0, grasped at y = length: a smooth bending-like weight in [0, 1].
        t = local[:, 1] / length
        w = t * t * (3.0 - 2.0 * t)
        cloud = local + origin
        goal = cloud + w[:, None] * dx
        goal = goal[rng.permutation(p)]
        return {
            "cloud": torch.from_numpy(cloud.astype(np.float32)),
            "goal": torch.from_numpy(goal.astype(np.float32)),
            "dx": torch.from_numpy(dx.astype(np.float32)),
        }

    def summary(self) -> dict[str, object]:
        """What a checkpoint records about its training data."""
        return {
            "source": "synthetic",
            "pairs": self.n,
            "seed": self.seed,
            "num_points": self.num_points,
            "max_dx_m": self.max_dx,
        }


__all__ = ["SyntheticPairDataset"]
