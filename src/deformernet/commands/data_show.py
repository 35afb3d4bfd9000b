"""`deformernet data show`: a picture of a few training pairs and a histogram of the labels."""

from __future__ import annotations

from pathlib import Path

from deformernet.config import parse_command
from deformernet.data.config import ShowConfig
from deformernet.data.format import CorruptChunkError
from deformernet.data.show import show_dataset


def main(argv: list[str] | None = None) -> Path:
    """CLI entry (`deformernet data show PATH --out PNG`)."""
    cfg = parse_command(ShowConfig, argv, "data show")
    try:
        return show_dataset(cfg)
    except (ValueError, FileNotFoundError, CorruptChunkError) as exc:
        raise SystemExit(f"deformernet data show: error: {exc}") from exc
