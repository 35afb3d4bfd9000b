"""`deformernet evaluate model`: a checkpoint's displacement error on held-out data."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from deformernet.config import parse_command, save_json, save_resolved_config
from deformernet.evaluation.config import ModelErrorConfig
from deformernet.evaluation.model_error import heldout_error
from deformernet.models.zoo import resolve_checkpoint


def main(argv: list[str] | None = None) -> dict[str, Any]:
    cfg = parse_command(ModelErrorConfig, argv, "evaluate model")
    checkpoint = resolve_checkpoint(cfg.checkpoint, cfg.object.shape, cfg.object.stiffness)
    result = heldout_error(checkpoint, cfg.data, cfg.batch_size, cfg.split)
    same_seed = result["data_seed"] is not None and result["data_seed"] == result["train_data_seed"]
    if cfg.split == "all" and same_seed:
        print("warning: the dataset was generated with the training data's seed; it is not "
              "held out (--split val keeps the checkpoint's validation trajectories)")  # fmt: skip
    if cfg.split == "val" and not same_seed:
        print("warning: --split val on data from another seed: these trajectories are not the "
              "checkpoint's validation split")  # fmt: skip
    if cfg.out is not None:
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        save_resolved_config(cfg.out, cfg)
        save_json(Path(cfg.out) / "model_error.json", result)
    print(json.dumps(result, indent=2))
    return result
