"""`deformernet select-mp`: where to grasp, from an initial and a goal cloud file."""

from __future__ import annotations

import json
from typing import Any

from deformernet.config import parse_command
from deformernet.evaluation.config import SelectMPConfig
from deformernet.evaluation.manipulation_point import plot_selection, select_from_files


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """CLI entry (`deformernet select-mp ...`): the point as JSON on stdout."""
    cfg = parse_command(SelectMPConfig, argv, "select-mp")
    selection, inputs = select_from_files(cfg)
    out = selection.to_dict()
    out["manipulation_point_mm"] = [1000 * float(x) for x in selection.point]
    out["candidates"] = int(len(inputs.candidates))
    out["fixed_side"] = cfg.fixed_side
    if inputs.exclude is not None:
        out["excluded"] = inputs.exclude.tolist()
        out["exclude_radius_mm"] = inputs.exclude_radius * 1e3
    if cfg.picture is not None:
        out["picture"] = str(plot_selection(cfg.picture, inputs, selection))
    print(json.dumps(out))
    return out
