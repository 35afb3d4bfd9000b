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
from deformernet.models.zoo import GENERALIST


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
    """Default: src/deformernet/assets/models/<name> in this package, or assets/mp_regressor/<name>
    for a `train-mp-regressor` run, assets/mp_predictor/<name> for a `train-mp-predictor` run."""
    object_type: str | None = None
    """The name: default <shape>_<kpa>kpa; `generalist` for a model over every object type,
    `tissue` for the retraction model."""


def model_card(cfg: ExportConfig) -> dict:
    best = load_json(cfg.run / "best" / "config.json")
    with open(cfg.run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    data = best.get("data", {})
    gen = data.get("generate_config")
    trajectories = sum(data.get("trajectories", {}).values())
    meta_path = Path(data.get("path", "")) / "meta.json"
    if gen is None and data.get("path") and meta_path.is_file():  # regressor runs: the dataset's
        meta = load_json(meta_path)
        gen, trajectories = meta.get("config", {}), meta.get("counts", {}).get("trajectories")
    gen = gen or {}
    name = cfg.object_type or f"{cfg.shape}_{cfg.stiffness}kpa"
    card = {
        "object_type": name,
        "role": best.get("role", "displacement"),
        "training_data": {
            "command": cfg.data_command,
            "trajectories": trajectories,
            "pairs": data.get("pairs", {}),
            "seed": gen.get("seed"),
            "pairs_x_targets": [gen.get("pairs"), gen.get("targets")],
        },
        "training": {
            "command": cfg.train_command,
            "epochs_run": len(rows),
            "best_epoch": best.get("epoch"),
            "wall_seconds": round(sum(float(r["epoch_time_s"]) for r in rows), 1),
            "hardware": f"{platform.machine()}, {os.cpu_count()} CPU cores, no GPU",
            "world_size": best.get("world_size"),
            "initialised_from": best.get("train_config", {}).get("init"),
        },
        "validation": best.get("metrics", {}),
        "weights": "float16 (cast to float32 on load)",
    }
    if cfg.evaluation is not None:
        card["evaluation"] = _evaluation_card(load_json(cfg.evaluation), name)
    return card


def _evaluation_card(res: dict, name: str) -> dict:
    """This type's part of an `evaluate generalization` or `evaluate retraction` results.json."""
    if "summary" in res:
        notes = str(res.get("manipulation_point", "")).split("; ")
        own = [n.removeprefix(f"{name}: ") for n in notes if n.startswith(f"{name}: ")]
        if name == GENERALIST:  # one model for every type: the whole evaluation is its own
            own = ["; ".join(notes)]
        return {
            "command": "deformernet evaluate generalization (see README)",
            "manipulation_point": own[0] if own else "; ".join(notes),
            "summary": {
                k: v
                for k, v in res["summary"].items()
                if name == GENERALIST or k.startswith(f"{name}/")
            },
        }
    if "success_rate" in res and "planes" in res:
        return {
            "command": "deformernet evaluate retraction (see README)",
            "planes": res["planes"],
            "success_rate": res["success_rate"],
            "mean_seconds_per_plane": res.get("mean_seconds_per_plane"),
            "by_family": res.get("by_family"),
        }
    if "methods" in res and "goals_per_object" in res:
        return {
            "command": "deformernet evaluate mp (see README)",
            "goals": int(res["objects"]) * int(res["goals_per_object"]),
            "seed": res.get("seed"),
            "success": res.get("success"),
            "methods": res["methods"],
        }
    raise ValueError(
        "evaluation: expected a results.json of evaluate generalization, retraction or mp"
    )


def export_model(cfg: ExportConfig) -> Path:
    import torch

    from deformernet.models.config import PREDICTOR_ROLE, REGRESSOR_ROLE
    from deformernet.models.zoo import asset_path
    from deformernet.training.checkpoint import (
        folder_role,
        load_checkpoint,
        read_checkpoint_config,
        resolve_run_dir,
        save_checkpoint,
    )
    from deformernet.training.mp_predictor import load_mp_predictor

    role = folder_role(read_checkpoint_config(resolve_run_dir(cfg.run / "best"), None))
    if role == PREDICTOR_ROLE:
        model, config = load_mp_predictor(cfg.run / "best")
        kind = "mp_predictor"
    else:
        model, config = load_checkpoint(cfg.run / "best", role=None)
        kind = "mp_regressor" if folder_role(config) == REGRESSOR_ROLE else "models"
    name = cfg.object_type or f"{cfg.shape}_{cfg.stiffness}kpa"
    dest = cfg.dest or asset_path(kind, name)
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
