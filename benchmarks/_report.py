"""Shared by the benchmarks (not one itself): print the one JSON object, and keep it on request.

Every benchmark prints its result as one JSON object on stdout. With `--out` it also writes that
object to `benchmarks/results/<benchmark>.json`; `--out FILE` writes it to FILE instead.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def add_out_option(parser: argparse.ArgumentParser, name: str) -> None:
    """`--out [FILE]`: also write the JSON (default file `benchmarks/results/<name>.json`)."""
    parser.add_argument(
        "--out",
        nargs="?",
        const=RESULTS / f"{name}.json",
        default=None,
        type=Path,
        metavar="FILE",
        help=f"also write the JSON to FILE (no FILE: benchmarks/results/{name}.json)",
    )


def emit(result: dict, out: Path | None = None) -> None:
    """Print `result` as one JSON object; with `out`, also write it there (folders made)."""
    text = json.dumps(result)
    print(text)
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
