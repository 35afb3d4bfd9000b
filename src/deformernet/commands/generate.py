"""`deformernet generate`: record random manipulation trajectories as a training dataset."""

from __future__ import annotations

from pathlib import Path

from deformernet.config import parse_command
from deformernet.data.config import GenerateConfig
from deformernet.data.format import CorruptChunkError
from deformernet.data.generate import GenerationFailed, run_generate


def main(argv: list[str] | None = None) -> Path:
    """CLI entry (`deformernet generate`), generated from GenerateConfig by tyro."""
    cfg = parse_command(
        GenerateConfig,
        argv,
        "generate",
        "Generate DeformerNet training trajectories for one object type, or for "
        "several (--mix.families).",
    )
    try:
        return run_generate(cfg)
    except (ValueError, CorruptChunkError, FileNotFoundError, GenerationFailed) as exc:
        raise SystemExit(f"deformernet generate: error: {exc}") from exc
