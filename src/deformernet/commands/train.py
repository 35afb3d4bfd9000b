"""`deformernet train`: train DeformerNet on a generated dataset.

Two processes on one machine (DistributedDataParallel):

    torchrun --nproc_per_node 2 -m deformernet.commands.train --data DATA --out RUN
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from deformernet.config import command_line, parse_command
from deformernet.training.config import TrainConfig
from deformernet.training.train import run_training


def main(argv: Sequence[str] | None = None) -> Path:
    """CLI entry (`deformernet train ...`): parse `TrainConfig` with tyro and train."""
    cfg = parse_command(TrainConfig, argv, "train")
    return run_training(cfg, command_line("train", argv))


if __name__ == "__main__":  # torchrun -m deformernet.commands.train
    main()
