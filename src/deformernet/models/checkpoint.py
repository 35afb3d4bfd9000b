"""Model folders on disk: `model.safetensors` + `config.json`, written atomically, never pickled.

The folder I/O under `models.pretrained.PretrainedModel` (which knows the model types) and
`resolve_pretrained`, the one function that turns what a user types into a model folder:

* `shipped:<name>` - a model shipped in the package (`assets/<kind>/<name>`);
* a run folder (what a training command writes) - its `best/`, else its `last/`;
* a model folder (`best/`, `last/`, a shipped or exported copy), or its `model.safetensors` /
  `config.json`.

A model folder holds `model.safetensors` (the tensors; float32, or float16 for a shipped copy,
with the format tag in the metadata) and `config.json` (format tag and version, role,
architecture, then what the trainer records: labels, data summary, metrics, epoch). A
resumable run's `last/` also holds `optimizer.safetensors` (Adam moments) and
`training_state.json` (optimizer hyper-parameters, LR scheduler, epoch, best metric), which
`--resume` reads.

Folders are written to a temporary sibling and swapped in with renames, so a reader (or a crash)
sees the old folder or the new one, never a mix. If a crash falls between the two renames, the
previous folder survives as `.<name>.old` and `resolve_pretrained` finds it.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from deformernet.config import atomic_write_text, fsync_dir, load_json, to_dict

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
OPTIMIZER_FILE = "optimizer.safetensors"
STATE_FILE = "training_state.json"
RUN_LAYOUT = ("best", "last")
"""The model folders of a run folder, in the order `resolve_pretrained` picks them."""
SHIPPED = "shipped:"


def save_tensors(path: Path, tensors: Mapping[str, torch.Tensor], meta: dict[str, str]) -> None:
    save_file(
        {k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(path), metadata=meta
    )
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def load_tensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Read a safetensors file; any damage becomes a ValueError that names the file."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ValueError(
            f"{path}: not a readable safetensors file (truncated or foreign?): {exc}"
        ) from exc
    return tensors, meta


def replace_dir(tmp: Path, target: Path) -> None:
    """Swap `tmp` in as `target` with renames (the old folder is kept until the swap is done)."""
    old = target.parent / f".{target.name}.old"
    if old.exists():
        shutil.rmtree(old)
    if target.exists():
        os.replace(target, old)
    os.replace(tmp, target)
    fsync_dir(target.parent)
    if old.exists():
        shutil.rmtree(old)


def resolve_pretrained(spec: str | os.PathLike[str], kind: str | Sequence[str] = ()) -> Path:
    """The model folder `spec` names: `shipped:<name>` (looked up under assets/<kind>/, the
    kinds tried in order), a run folder (its best/, else its last/), a model folder or one of
    its files; FileNotFoundError when there is none."""
    text = str(spec)
    if text.startswith(SHIPPED):
        from deformernet.models.zoo import asset_path  # zoo imports the simulator (mujoco)

        name = text.removeprefix(SHIPPED)
        kinds = (kind,) if isinstance(kind, str) else tuple(kind)
        tried = [asset_path(k, name) for k in kinds]
        for path in tried:
            if (path / MODEL_FILE).is_file():
                return path
        where = ", ".join(str(p) for p in tried) or "no shipped models of this type"
        raise FileNotFoundError(f"{text}: no such shipped model (looked in {where})")
    p = Path(spec)
    if p.is_file() and p.name in (MODEL_FILE, CONFIG_FILE):
        return p.parent
    if p.is_dir():
        if not (p / CONFIG_FILE).is_file():
            for sub in RUN_LAYOUT:
                if (p / sub).is_dir() or (p / f".{sub}.old").is_dir():
                    return resolve_pretrained(p / sub)
        return p
    old = p.parent / f".{p.name}.old"
    if old.is_dir():  # a crash between the two renames of replace_dir
        return old
    if p.exists():
        raise ValueError(f"{p}: expected a model folder or its {MODEL_FILE} / {CONFIG_FILE}")
    raise FileNotFoundError(f"{p}: no such checkpoint (model folder, run folder or shipped:NAME)")


def write_folder(
    directory: str | os.PathLike[str],
    tensors: Mapping[str, torch.Tensor],
    config: Mapping[str, Any],
    extra: Callable[[Path], None] | None = None,
) -> Path:
    """Write `tensors` (model.safetensors) and `config` (config.json) as one folder, atomically.

    The safetensors metadata repeats config's `format` (and `format_version`); `extra(tmp)` may
    add files (an optimizer state) before the folder is swapped in.
    """
    target = Path(directory)
    meta = {"format": str(config["format"])}
    if "format_version" in config:
        meta["format_version"] = str(config["format_version"])
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        save_tensors(tmp / MODEL_FILE, tensors, meta)
        atomic_write_text(tmp / CONFIG_FILE, json.dumps(to_dict(dict(config)), indent=2) + "\n")
        if extra is not None:
            extra(tmp)
        for f in tmp.iterdir():  # temp-file writers leave 0600; checkpoints are shared files
            f.chmod(0o644)
        tmp.chmod(0o755)
        fsync_dir(tmp)
        replace_dir(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def optimizer_writer(
    fmt: str, optimizer: torch.optim.Optimizer, training_state: Mapping[str, Any] | None
) -> Callable[[Path], None]:
    """`write_folder`'s `extra`: the optimizer state and `training_state` beside the model."""

    def write(tmp: Path) -> None:
        tensors, opt_meta = _optimizer_to_safetensors(optimizer)
        save_tensors(tmp / OPTIMIZER_FILE, tensors, {"format": fmt + "-optimizer"})
        payload = {"optimizer": opt_meta, **dict(training_state or {})}
        atomic_write_text(tmp / STATE_FILE, json.dumps(to_dict(payload), indent=2) + "\n")

    return write


def _optimizer_to_safetensors(
    optimizer: torch.optim.Optimizer,
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split an optimizer state_dict into tensors (for safetensors) and JSON-ready values."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, pstate in sd["state"].items():
        for key, value in pstate.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{pid}.{key}"] = value
            else:
                scalars.setdefault(str(pid), {})[key] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def load_training_state(
    path: str | os.PathLike[str], optimizer: torch.optim.Optimizer
) -> dict[str, Any]:
    """Restore `optimizer` from a resumable checkpoint folder; return training_state.json."""
    directory = resolve_pretrained(path)
    state_path = directory / STATE_FILE
    state = load_json(state_path)
    if not isinstance(state, dict) or "optimizer" not in state:
        raise ValueError(f"{state_path}: not a training state (no 'optimizer' entry)")
    tensors, _ = load_tensors(directory / OPTIMIZER_FILE)
    opt_meta = state["optimizer"]
    per_param: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        _, pid, key = name.split(".", 2)
        per_param.setdefault(int(pid), {})[key] = value
    for pid, values in opt_meta.get("scalars", {}).items():
        per_param.setdefault(int(pid), {}).update(values)
    groups = opt_meta["param_groups"]
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    try:
        optimizer.load_state_dict({"state": per_param, "param_groups": groups})
    except (ValueError, KeyError, RuntimeError) as exc:
        raise ValueError(f"{directory}: optimizer state does not fit this model ({exc})") from exc
    return state


__all__ = [
    "CONFIG_FILE",
    "MODEL_FILE",
    "OPTIMIZER_FILE",
    "RUN_LAYOUT",
    "STATE_FILE",
    "load_tensors",
    "load_training_state",
    "optimizer_writer",
    "replace_dir",
    "resolve_pretrained",
    "save_tensors",
    "write_folder",
]
