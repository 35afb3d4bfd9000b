"""`deformernet export-model`: ship a trained run as a package asset with its model card.

The card records what a user needs to trust the file: the data it learned from (counts, seed,
the command), how it was trained (epochs, time, hardware) and what the evaluation measured.
"""

from __future__ import annotations

import csv
import json
import os
import platform
from dataclasses import dataclass
from pathlib import Path

from deformernet.config import load_json


@dataclass
class ExportConfig:
    """Export RUN's best checkpoint (float16) to the package's shipped models."""

    run: Path
    """Training run folder (holds best/, metrics.csv, resolved_config.json)."""
    shape: str = "box"
    stiffness: int = 5
    evaluation: Path | None = None
    """results.json of `deformernet evaluate generalization` for this model (its summary)."""
    data_command: str = ""
    train_command: str = ""
    dest: Path | None = None
    """Default: src/deformernet/assets/models/<shape>_<kpa>kpa in this package."""


def model_card(cfg: ExportConfig) -> dict:
    best = load_json(cfg.run / "best" / "config.json")
    with open(cfg.run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    data = best.get("data", {})
    card = {
        "object_type": f"{cfg.shape}_{cfg.stiffness}kpa",
        "training_data": {
            "command": cfg.data_command,
            "trajectories": sum(data.get("trajectories", {}).values()),
            "pairs": data.get("pairs", {}),
            "seed": data.get("generate_config", {}).get("seed"),
            "pairs_x_targets": [
                data.get("generate_config", {}).get("pairs"),
                data.get("generate_config", {}).get("targets"),
            ],
        },
        "training": {
            "command": cfg.train_command,
            "epochs_run": len(rows),
            "best_epoch": best.get("epoch"),
            "wall_seconds": round(sum(float(r["epoch_time_s"]) for r in rows), 1),
            "hardware": f"{platform.machine()}, {os.cpu_count()} CPU cores, no GPU",
            "world_size": best.get("world_size"),
        },
        "validation": best.get("metrics", {}),
        "weights": "float16 (cast to float32 on load)",
    }
    if cfg.evaluation is not None:
        res = load_json(cfg.evaluation)
        card["evaluation"] = {
            "command": "deformernet evaluate generalization (see README)",
            "manipulation_point": res.get("manipulation_point"),
            "summary": res.get("summary", {}),
        }
    return card


def export_model(cfg: ExportConfig) -> Path:
    import torch

    from deformernet.models.zoo import assets_dir
    from deformernet.training.checkpoint import load_checkpoint, save_checkpoint

    dest = cfg.dest or assets_dir() / "models" / f"{cfg.shape}_{cfg.stiffness}kpa"
    model, config = load_checkpoint(cfg.run / "best")
    skip = {"format", "format_version", "model", "architecture", "parameters", "dtype"}
    info = {k: v for k, v in config.items() if k not in skip}
    info["exported_from"] = cfg.run.name
    info["model_card"] = model_card(cfg)
    return save_checkpoint(dest, model, info, dtype=torch.float16)


def main(argv: list[str] | None = None) -> None:
    import tyro

    cfg = tyro.cli(ExportConfig, args=argv, description=ExportConfig.__doc__)
    dest = export_model(cfg)
    print(json.dumps({"exported": str(dest), "bytes": (dest / "model.safetensors").stat().st_size}))
