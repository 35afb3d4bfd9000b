"""`deformernet train-keypoints`: train the Transporter keypoint network (where to grasp)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from deformernet.config import parse_command
from deformernet.training.config import KeypointTrainConfig
from deformernet.training.keypoints import train_keypoints


def main(argv: Sequence[str] | None = None) -> Path:
    """CLI entry (`deformernet train-keypoints ...`)."""
    cfg = parse_command(KeypointTrainConfig, argv, "train-keypoints")
    run = train_keypoints(cfg)
    print(f"wrote {run}/best, {run}/last, {run}/metrics.csv")
    return run
