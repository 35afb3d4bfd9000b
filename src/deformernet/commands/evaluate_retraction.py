"""`deformernet evaluate retraction`: surgical retraction on random planes: success, tissue
beyond the plane, kidney exposure."""

from __future__ import annotations

from deformernet.config import parse_command
from deformernet.evaluation.retraction import EvaluateRetractionConfig, evaluate_retraction


def main(argv: list[str] | None = None) -> None:
    """CLI entry: `deformernet evaluate retraction [--planes 100] [--policy oracle] ...`."""
    cfg = parse_command(EvaluateRetractionConfig, argv, "evaluate retraction")
    r = evaluate_retraction(cfg)
    print(
        f"wrote {cfg.out / 'results.json'}: success {100 * r['success_rate']:.0f}% of "
        f"{r['planes']} planes, {r['mean_seconds_per_plane']:.1f} s per plane"
    )
