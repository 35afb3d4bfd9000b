"""`deformernet export-model`: ship a trained run as a package asset with its model card.

The card records what a user needs to trust the file: the data it learned from (counts, seed,
the command), how it was trained (epochs, time, hardware) and what the evaluation measured.
The commands, times and hardware are the ones the run and its dataset recorded themselves
(their provenance); a command given by hand is marked so, and a run that recorded none says
"not recorded".
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from deformernet.baselines.fpfh import FpfhModel
from deformernet.baselines.rl import ActorCritic
from deformernet.config import (
    OUT_DIR,
    hardware_summary,
    load_json,
    parse_command,
)
from deformernet.models.checkpoint import resolve_pretrained
from deformernet.models.zoo import GENERALIST, TWO_ARM_GENERALIST
from deformernet.sim.objects import ObjectType, ObjectTypeArgs


@dataclass
class ExportConfig:
    """Export RUN's checkpoint (float16) to the package's shipped models, with its card."""

    run: Path
    """Training run folder: its best/ (else last/, as `train-rl` writes), metrics.csv or
    metrics.json, resolved_config.json."""
    object: ObjectTypeArgs = field(default_factory=ObjectType)
    """The type the model is for (`--shape`, `--stiffness`): its default name."""
    evaluation: Path | None = None
    """results.json of `deformernet evaluate generalization` for this model (its summary)."""
    data_command: str = ""
    """The dataset's command; default: what the dataset's meta.json recorded. Given here, the
    card marks it "(given by hand)"."""
    train_command: str = ""
    """The training command; default: what the run recorded. Given here, the card marks it
    "(given by hand)"."""
    evaluation_command: str = ""
    """The evaluation's command; default: what --evaluation's results.json recorded. Given here,
    the card marks it "(given by hand)"."""
    dest: Annotated[Path | None, OUT_DIR] = None
    """Default: src/deformernet/assets/<kind>/<name> in this package, where the kind follows the
    run: models (`train`), mp_regressor, mp_predictor, keypoints, fpfh (`train-fpfh`), rl
    (`train-rl`)."""
    object_type: str | None = None
    """The name: default <shape>_<kpa>kpa; `generalist` for a model over every object type,
    `tissue` for the retraction model."""


BASELINE_MODELS = (FpfhModel, ActorCritic)
"""The baselines' model types (registered on import): the models/ types register themselves
when a folder is read, these live a layer above and are imported here so that their runs
export too."""

NOT_RECORDED = "not recorded"


def run_provenance(run: Path, best: dict[str, Any]) -> dict[str, Any]:
    """What the run recorded about itself: resolved_config.json's final provenance, else the
    best checkpoint's; {} for runs older than provenance records.

    A run stopped before it finished (killed, or still running) has in resolved_config.json
    only the record written at its start (no end time, wall hours near 0); each checkpoint
    saved since holds the record as of its epoch, so the one with the most wall hours among
    best/ and last/ is taken instead: its hours are the run's up to that checkpoint."""
    resolved = run / "resolved_config.json"
    prov = load_json(resolved).get("provenance") if resolved.is_file() else None
    if isinstance(prov, dict) and prov.get("finished_utc"):
        return prov
    records = [prov, best.get("provenance")]
    last = run / "last" / "config.json"
    if last.is_file():
        records.append(load_json(last).get("provenance"))
    records = [r for r in records if isinstance(r, dict)]
    if not records:
        return {}
    return max(records, key=lambda r: float(r.get("wall_hours") or 0.0))


def _by_hand(given: str, recorded: str | None) -> str:
    """The card's command: the one given by hand (marked so), else the recorded one."""
    if given:
        return f"{given} (given by hand)"
    return recorded or NOT_RECORDED


def _data_runs(prov: dict[str, Any], data: dict[str, Any]) -> list[dict[str, Any]]:
    """The last generate run recorded in each data folder's meta.json (command, hardware)."""
    paths = [d["path"] for d in prov.get("data", []) if isinstance(d, dict) and "path" in d]
    if not paths:
        nested = data.get("datasets", [])
        paths = [d.get("path") for d in nested] if nested else [data.get("path")]
    out = []
    for path in paths:
        meta_path = Path(str(path or "")) / "meta.json"
        if not path or not meta_path.is_file():
            continue
        runs = [r for r in load_json(meta_path).get("runs") or [] if isinstance(r, dict)]
        if runs:
            out.append(runs[-1])
    return out


def _one_or_list(values: list[Any]) -> Any:
    """One dataset's value as it is, several datasets' as a list (None without a dataset)."""
    return values[0] if len(values) == 1 else (values or None)


def model_card(cfg: ExportConfig) -> dict:
    """The card of RUN's checkpoint, best/ or else last/ (see the module docstring)."""
    best = load_json(resolve_pretrained(cfg.run) / "config.json")
    prov = run_provenance(cfg.run, best)
    epochs_run, wall_seconds = _run_length(cfg.run)
    data = best.get("data") or best.get("training_data") or {}
    gens = [data["generate_config"]] if data.get("generate_config") else []
    trajectories = sum(data.get("trajectories", {}).values())
    if not gens:  # regressor / predictor runs: each dataset's meta.json (several may be read)
        paths = [d.get("path") for d in data.get("datasets", [])] or [data.get("path")]
        metas = [
            load_json(Path(p) / "meta.json")
            for p in paths
            if p and (Path(p) / "meta.json").is_file()
        ]
        gens = [m.get("config", {}) for m in metas]
        trajectories = sum(int(m.get("counts", {}).get("trajectories") or 0) for m in metas)
    name = cfg.object_type or cfg.object.name
    data_runs = _data_runs(prov, data)
    data_commands = [r["command"] for r in data_runs if r.get("command")]
    data_hw = [hardware_summary(r["hardware"]) for r in data_runs if r.get("hardware")]
    hardware = hardware_summary(prov["hardware"]) if prov.get("hardware") else NOT_RECORDED
    card = {
        "object_type": name,
        "role": best.get("role", "displacement"),
        "training_data": {
            "command": _by_hand(cfg.data_command, "; ".join(data_commands)),
            "hardware": "; ".join(dict.fromkeys(data_hw)) or NOT_RECORDED,
            "trajectories": trajectories,
            "pairs": data.get("pairs", {}),
            "seed": _one_or_list([g.get("seed") for g in gens]),
            "pairs_x_targets": _one_or_list([[g.get("pairs"), g.get("targets")] for g in gens]),
        },
        "training": {
            "command": _by_hand(cfg.train_command, prov.get("command")),
            "epochs_run": epochs_run,
            "best_epoch": best.get("epoch"),
            "wall_seconds": wall_seconds,
            "started_utc": prov.get("started_utc", NOT_RECORDED),
            "finished_utc": prov.get("finished_utc") or NOT_RECORDED,
            "wall_hours": prov.get("wall_hours", NOT_RECORDED),
            "hardware": hardware,
            "world_size": prov.get("world_size", best.get("world_size")),
            "initialised_from": best.get("train_config", {}).get("init"),
        },
        "validation": best.get("metrics", {}),
        "weights": "float16 (cast to float32 on load)",
    }
    if best.get("role") == "rl":  # it learned from simulation: its data is interactions
        card["training_data"], card["validation"] = _rl_card(cfg.run)
        card["training"]["updates_run"] = card["training"].pop("epochs_run")
        card["training"].pop("best_epoch")  # the last update ships: PPO keeps no best
    if cfg.evaluation is not None:
        res = load_json(cfg.evaluation)
        card["evaluation"] = {
            "command": _by_hand(cfg.evaluation_command, res.get("command")),
            **_evaluation_card(res, name),
        }
    return card


def _run_length(run: Path) -> tuple[int, float | None]:
    """(epochs or updates run, training seconds): metrics.csv's epoch rows for the servo-model
    trainers, metrics.json (history or updates, seconds) for train-fpfh and train-rl."""
    if (run / "metrics.csv").is_file():
        with open(run / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
        return len(rows), round(sum(float(r["epoch_time_s"]) for r in rows), 1)
    m = load_json(run / "metrics.json")
    seconds = m.get("seconds")
    return len(m.get("history") or m.get("updates") or []), (
        None if seconds is None else round(float(seconds), 1)
    )


def _rl_card(run: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """An RL agent's data (environment interactions, against its reference) and outcome
    (success of its real training episodes, early and late)."""
    m = load_json(run / "metrics.json")
    setup = load_json(run / "resolved_config.json").get("config", {})
    ok = [bool(v) for v in m.get("episode_success", [])]
    window = min(100, len(ok))
    data = {
        "environment": setup.get("env"),
        "task": setup.get("task"),
        "env_steps": m.get("env_steps"),
        "episodes": m.get("episodes"),
        "target_env_steps": m.get("target_env_steps"),
        "reference_data": setup.get("reference_data"),
        "multiplier": setup.get("multiplier"),
    }
    outcome = {
        "success_threshold_chamfer_paper": setup.get("ppo", {}).get("success_chamfer_paper"),
        f"success_first_{window}_episodes": sum(ok[:window]) / window if window else None,
        f"success_last_{window}_episodes": sum(ok[-window:]) / window if window else None,
        "final_mean_return": m.get("final_mean_return"),
    }
    return data, outcome


def _evaluation_card(res: dict, name: str) -> dict:
    """This type's part of an `evaluate generalization` or `evaluate retraction` results.json."""
    if "summary" in res:
        notes = str(res.get("manipulation_point", "")).split("; ")
        own = [n.removeprefix(f"{name}: ") for n in notes if n.startswith(f"{name}: ")]
        whole = name in (GENERALIST, TWO_ARM_GENERALIST)
        if whole:  # one model for every type: the whole evaluation is its own
            own = ["; ".join(notes)]
        return {
            "manipulation_point": own[0] if own else "; ".join(notes),
            "summary": {
                k: v for k, v in res["summary"].items() if whole or k.startswith(f"{name}/")
            },
        }
    if "success_rate" in res and "planes" in res:
        return {
            "planes": res["planes"],
            "success_rate": res["success_rate"],
            "mean_seconds_per_plane": res.get("mean_seconds_per_plane"),
            "by_family": res.get("by_family"),
        }
    if "methods" in res and "goals_per_object" in res:
        return {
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

    from deformernet.models.pretrained import IDENTITY_KEYS, PretrainedModel
    from deformernet.models.zoo import asset_path

    model = PretrainedModel.from_pretrained(cfg.run)
    if model.shipped is None:
        raise ValueError(f"{cfg.run}: a {model.role!r} model does not ship with the package")
    name = cfg.object_type or cfg.object.name
    dest = cfg.dest or asset_path(model.shipped, name)
    skip = {*IDENTITY_KEYS, "parameters", "dtype"}
    info = {k: v for k, v in model.info.items() if k not in skip}
    info["exported_from"] = cfg.run.name
    info["model_card"] = model_card(cfg)
    return model.save_pretrained(dest, info, dtype=torch.float16)


def main(argv: list[str] | None = None) -> None:
    cfg = parse_command(ExportConfig, argv, "export-model")
    dest = export_model(cfg)
    print(json.dumps({"exported": str(dest), "bytes": (dest / "model.safetensors").stat().st_size}))
