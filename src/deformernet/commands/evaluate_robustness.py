"""`deformernet evaluate robustness`: success and final Chamfer vs simulated depth-sensor noise."""

from __future__ import annotations

from deformernet.config import parse_command
from deformernet.evaluation.robustness import RobustnessConfig, run_robustness


def main(argv: list[str] | None = None) -> None:
    cfg = parse_command(RobustnessConfig, argv, "evaluate robustness")
    res = run_robustness(cfg)
    for lv in res["levels"]:
        print(
            f"level {lv['level']} sigma0 {lv['depth_sigma_mm']:.1f} mm dropout "
            f"{lv['dropout']:.2f} goals {lv['goal_mode']:5s}: success {lv['success_rate']:.0%} "
            f"(true {lv['success_rate_true']:.0%}), final chamfer_mm "
            f"{lv['median_final_chamfer_mm']:.2f} (true {lv['median_final_chamfer_true_mm']:.2f})"
        )
    print(f"wrote {cfg.out}/results.json, results.csv, robustness.png")
