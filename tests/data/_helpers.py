"""The smallest, fastest `generate` config, shared by the data, training and grasp-selection
tests (and `tiny_box_data` in conftest)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from deformernet.data.config import GenerateConfig
from deformernet.sim.objects import ObjectChoice
from deformernet.sim.world import WorldConfig


def tiny_generate_config(out: Path, **kw: Any) -> GenerateConfig:
    """`generate` at its smallest: 2 pairs x 2 targets of 150-vertex meshes, small moves, a short
    hold and settle, no progress bar, into `out`; `kw` replaces or adds config fields."""
    base: dict[str, Any] = {
        "pairs": 2,
        "targets": 2,
        "object": ObjectChoice(target_vertices=150),
        "displacement_scale": 0.3,
        "progress": False,
        "world": WorldConfig(hold_time=0.2, settle_time=0.5),
    }
    return GenerateConfig(out=out, **{**base, **kw})
