"""`deformernet train-mp-predictor`: train the dense manipulation-point predictor."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from deformernet.config import command_line, parse_command
from deformernet.training.config import MPPredictorTrainConfig
from deformernet.training.mp_predictor import train_mp_predictor


def main(argv: Sequence[str] | None = None) -> Path:
    """CLI entry (`deformernet train-mp-predictor ...`)."""
    cfg = parse_command(MPPredictorTrainConfig, argv, "train-mp-predictor")
    run = train_mp_predictor(cfg, command_line("train-mp-predictor", argv))
    print(f"wrote {run}/best, {run}/last, {run}/metrics.csv")
    return run
