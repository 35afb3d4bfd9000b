"""`deformernet evaluate wrapping`: two-arm tissue wrapping on random vessel placements:
success (coverage >= 95 %), coverage per placement, optional video and Rerun recording."""

from __future__ import annotations

from deformernet.config import parse_command
from deformernet.evaluation.wrapping import EvaluateWrappingConfig, evaluate_wrapping


def main(argv: list[str] | None = None) -> None:
    """CLI entry: `deformernet evaluate wrapping [--placements 20] [--video wrap.gif] ...`."""
    cfg = parse_command(EvaluateWrappingConfig, argv, "evaluate wrapping")
    r = evaluate_wrapping(cfg)
    print(
        f"wrote {cfg.out / 'results.json'}, coverage.png: {r['successes']}/{r['placements']} "
        f"placements covered >= 95 % (median {100 * r['median_final_coverage']:.1f} %), "
        f"{r['mean_seconds_per_placement']:.1f} s per placement"
    )
