"""`deformernet train-mp-regressor`: train the (initial, goal) -> grasp point regressor baseline."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from deformernet.config import command_line, parse_command
from deformernet.training.config import MPRegressorTrainConfig
from deformernet.training.mp_regressor import train_mp_regressor


def main(argv: Sequence[str] | None = None) -> Path:
    """CLI entry (`deformernet train-mp-regressor ...`)."""
    cfg = parse_command(MPRegressorTrainConfig, argv, "train-mp-regressor")
    run = train_mp_regressor(cfg, command_line("train-mp-regressor", argv))
    print(f"wrote {run}/best, {run}/last, {run}/metrics.csv")
    return run
