"""`deformernet retract`: retract the tissue past a plane over the kidney; a GIF/MP4 with the
plane drawn."""

from __future__ import annotations

from deformernet.config import parse_command
from deformernet.evaluation.retraction import RetractConfig, retract


def main(argv: list[str] | None = None) -> None:
    """CLI entry: `deformernet retract --plane "nx ny nz d" [--out retraction.gif] ...`."""
    cfg = parse_command(RetractConfig, argv, "retract")
    s = retract(cfg)
    print(
        f"wrote {cfg.out}: {'success' if s['success'] else 'failure'} after {s['rounds']} rounds "
        f"({s['steps']} steps, {s['seconds']:.0f} s); {100 * s['fraction_beyond']:.1f}% of the "
        f"tissue beyond the plane, kidney exposure {s['initial_kidney_exposure']:.2f} -> "
        f"{s['kidney_exposure']:.2f}"
    )
