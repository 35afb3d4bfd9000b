"""`deformernet evaluate generalization`: servo to unseen goals inside and outside the training
range; results, box plot, success-vs-tolerance curve."""

from __future__ import annotations

from deformernet.config import parse_command
from deformernet.evaluation.error_sources import format_error_sources
from deformernet.evaluation.generalization import (
    GeneralizationConfig,
    format_beside,
    format_table,
    format_tolerance_table,
    run_generalization,
)


def main(argv: list[str] | None = None) -> None:
    cfg = parse_command(GeneralizationConfig, argv, "evaluate generalization")
    res = run_generalization(cfg)
    print(f"manipulation point: {res['manipulation_point']}")
    print(format_table(res["summary"], res["tolerances"]))
    print(res["tolerance_note"])
    if "success_vs_tolerance" in res:
        print(format_tolerance_table(res["success_vs_tolerance"]))
    if res.get("error_sources"):
        print(format_error_sources(res["error_sources"]))
    if res.get("oracle_beside"):
        print(format_beside(res["oracle_beside"], "oracle"))
    if res.get("compare_one_arm"):
        print(format_beside(res["compare_one_arm"], "one_arm"))
    if res.get("compare_one_arm_rotation"):
        print(format_beside(res["compare_one_arm_rotation"], "one_arm_rotation"))
    for group, rot in (res.get("rotation") or {}).items():
        deg = {k: "-" if v is None else f"{v:.1f}" for k, v in rot.items()}
        print(
            f"{group}: goal turn {deg['median_goal_turn_deg']} deg, tool rotation left "
            f"{deg['median_final_rotation_error_deg']} deg (one-arm model: "
            f"{deg['median_one_arm_final_rotation_error_deg']}; one-arm rotation model: "
            f"{deg['median_one_arm_rotation_final_rotation_error_deg']}), medians"
        )
    print(
        f"wrote {cfg.out}/results.json, results.csv, final_chamfer_boxplot.png, "
        "success_vs_tolerance.png"
    )
