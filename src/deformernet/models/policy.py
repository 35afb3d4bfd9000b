"""`load_policy`: a trained DeformerNet as a callable controller (clouds in, metres out).

    policy = deformernet.load_policy("runs/box/best")
    policy.set_goal(goal_cloud)            # encoded once
    dx = policy.predict(current_cloud)     # (3,) tool displacement in metres, per servo step
    dx = policy(current_cloud, goal_cloud) # one-off, leaves the cached goal alone

Inputs are validated (N x 3, finite, >= 64 points) and FPS-resampled to the network's size.
Weights come from safetensors + JSON only; no pickle is ever read.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from deformernet.geometry import check_cloud, resample_cloud
from deformernet.models.deformernet import DeformerNet

MIN_POINTS = 64


def _start_index(points: np.ndarray) -> int:
    """FPS start that does not depend on the point order: the point farthest from the centroid."""
    return int(np.argmax(((points - points.mean(axis=0)) ** 2).sum(axis=1)))


class DeformerNetPolicy:
    """Wraps a `DeformerNet` for closed-loop use; outputs are displacements in metres."""

    def __init__(
        self,
        model: DeformerNet,
        label_scale: float = 1000.0,
        device: str | torch.device = "cpu",
        min_points: int = MIN_POINTS,
    ) -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.label_scale = float(label_scale)
        self.min_points = int(min_points)
        self.num_points = model.cfg.encoder.num_points
        self._goal_feat: torch.Tensor | None = None

    def _prepare(self, cloud: object, name: str) -> torch.Tensor:
        pts = check_cloud(cloud, name, min_points=self.min_points)
        if pts.shape[0] != self.num_points:
            pts = resample_cloud(pts, self.num_points, start_index=_start_index(pts))
        return (
            torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32))
            .unsqueeze(0)
            .to(self.device)
        )

    @torch.no_grad()
    def encode(self, cloud: object, name: str = "cloud") -> torch.Tensor:
        """The encoder feature [1, C] of one cloud (geometry computed on the fly)."""
        return self.model.encode(self._prepare(cloud, name))

    def set_goal(self, goal: object) -> None:
        """Encode and cache the goal cloud; `predict` reuses it every step."""
        self._goal_feat = self.encode(goal, "goal")

    def clear_goal(self) -> None:
        self._goal_feat = None

    @property
    def has_goal(self) -> bool:
        return self._goal_feat is not None

    @torch.no_grad()
    def _displacement(self, current_feat: torch.Tensor, goal_feat: torch.Tensor) -> np.ndarray:
        out = self.model.forward_from_features(current_feat, goal_feat)[0]
        dx = out.double().cpu().numpy() / self.label_scale
        if not np.isfinite(dx).all():
            raise FloatingPointError(f"model output is not finite: {dx.tolist()}")
        return dx

    def predict(self, current: object) -> np.ndarray:
        """Displacement (3,) in metres towards the goal given to `set_goal`."""
        if self._goal_feat is None:
            raise RuntimeError("no goal: call set_goal(goal_cloud) before predict(current)")
        return self._displacement(self.encode(current, "current"), self._goal_feat)

    def __call__(self, current: object, goal: object) -> np.ndarray:
        """Displacement (3,) in metres from `current` towards `goal` (the cached goal is kept)."""
        cur = self.encode(current, "current")
        return self._displacement(cur, self.encode(goal, "goal"))


def load_policy(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> DeformerNetPolicy:
    """Load a checkpoint folder (or its model.safetensors / config.json) as a policy.

    Float16-stored weights are cast to float32. A truncated, foreign or mismatched file raises
    ValueError naming it; a missing one FileNotFoundError.
    """
    from deformernet.training.checkpoint import load_checkpoint

    model, config = load_checkpoint(path, device=device)
    labels = config.get("labels", {})
    scale = float(labels.get("scale_from_metres", 1000.0)) if isinstance(labels, dict) else 1000.0
    return DeformerNetPolicy(model, label_scale=scale, device=device)


__all__ = ["DeformerNetPolicy", "MIN_POINTS", "load_policy"]
