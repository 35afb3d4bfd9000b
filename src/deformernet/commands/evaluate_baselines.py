"""`deformernet evaluate baselines`: DeformerNet vs RRT vs PPO+HER vs FPFH on the same goals."""

from __future__ import annotations

import sys

from deformernet.config import parse_command
from deformernet.evaluation.baselines import BaselinesConfig, compute_table, run_baselines


def main(argv: list[str] | None = None) -> None:
    cfg = parse_command(BaselinesConfig, argv, "evaluate baselines")
    res = run_baselines(cfg)
    for m, why in res["methods_left_out"].items():
        print(f"left out {m}: {why}", file=sys.stderr)
    print(compute_table(res), end="")
    for m, v in res["methods"].items():
        rates = ", ".join(f"{k}: {r:.0%}" for k, r in list(v["success_by_tolerance"].items())[::4])
        print(f"{m:12s} success by chamfer_paper tolerance  {rates}")
    print(f"wrote {cfg.out}/results.json, results.csv, compute_time.md, success_vs_tolerance.png")
