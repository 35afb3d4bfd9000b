"""`deformernet evaluate mp`: oracle vs keypoint vs regression vs random grasp selection."""

from __future__ import annotations

import sys
from typing import Any

from deformernet.config import parse_command
from deformernet.evaluation.config import MPEvalConfig
from deformernet.evaluation.manipulation_point import run_mp_evaluation


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """CLI entry (`deformernet evaluate mp ...`)."""
    cfg = parse_command(MPEvalConfig, argv, "evaluate mp")
    res = run_mp_evaluation(cfg)
    for m, why in res["methods_left_out"].items():
        print(f"left out {m}: {why}", file=sys.stderr)

    def fmt(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    for m, v in res["methods"].items():
        print(
            f"{m:10s} n={v['episodes']:3d}  success {fmt(v['success_rate'])}  "
            f"final chamfer_mm {fmt(v['median_final_chamfer_mm'])}  "
            f"grasp error {fmt(v['median_mp_error_mm'])} mm"
        )
    print(
        f"wrote {cfg.out}/results.json, results.csv, final_chamfer_by_method.png, "
        "mp_error_by_method.png"
    )
    return res
