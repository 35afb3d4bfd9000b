"""`deformernet train-rl`: train the PPO + hindsight-relabelling baseline."""

from __future__ import annotations

from deformernet.baselines.config import TrainRLConfig
from deformernet.baselines.rl import train_rl
from deformernet.config import parse_command


def main(argv: list[str] | None = None) -> None:
    cfg = parse_command(TrainRLConfig, argv, "train-rl")
    m = train_rl(cfg)
    print(
        f"PPO+HER: {m['env_steps']} env steps, {m['episodes']} episodes, {m['seconds']:.0f} s; "
        f"wrote {cfg.out}/last"
    )
