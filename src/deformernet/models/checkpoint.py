"""Checkpoint folders: `model.safetensors` + `config.json`, written atomically, never pickled.

The one place checkpoint I/O lives: models/ sits below training/, control/ and baselines/, so
every loader here can be imported by any layer above it. `save_pretrained` / `from_pretrained`
are the generic pair, in the spirit of LeRobot's `PreTrainedPolicy.save_pretrained` /
`from_pretrained`: tensors in safetensors, a JSON config with a `format` tag and a `role` (what
the folder is for), the role checked on load with an error that names both roles. DeformerNet
(`save_checkpoint` / `load_checkpoint`), the manipulation-point regressor (`load_mp_regressor`),
the keypoint model (`models.keypoints`) and the dense predictor (`models.mp_predictor`) go
through them; the baselines' folders (`baselines._io`) use the same `check_role`.

A DeformerNet checkpoint folder holds:

* `model.safetensors` - the weights (float32, or float16 for a shipped copy);
* `config.json` - format tag and version, architecture, label scaling, training-data summary,
  validation metrics, epoch;
* in a run's `last/` folder also `optimizer.safetensors` (Adam moments) and
  `training_state.json` (optimizer hyper-parameters, LR scheduler, epoch, best metric), which
  `--resume` reads.

Folders are written to a temporary sibling and swapped in with renames, so a reader (or a crash)
sees the old folder or the new one, never a mix. If a crash falls between the two renames, the
previous folder survives as `.<name>.old` and `resolve_checkpoint_dir` finds it.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from deformernet.config import atomic_write_text, from_dict, fsync_dir, load_json, to_dict
from deformernet.models.config import REGRESSOR_ROLE
from deformernet.models.deformernet import DeformerNet, DeformerNetConfig

FORMAT = "deformernet-checkpoint"
FORMAT_VERSION = 1
MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
OPTIMIZER_FILE = "optimizer.safetensors"
STATE_FILE = "training_state.json"

ROLES: dict[str, str] = {
    "deformernet": "a DeformerNet shape-servo model (`deformernet train`)",
    "mp_regressor": "a manipulation-point regressor (`deformernet train-mp-regressor`)",
    "mp_predictor": "a dense manipulation-point predictor (`deformernet train-mp-predictor`)",
    "keypoints": "a keypoint network (`deformernet train-keypoints`)",
    "fpfh": "an FPFH + MLP baseline (`deformernet train-fpfh`)",
    "rl": "a PPO + HER baseline (`deformernet train-rl`)",
}
"""What a checkpoint folder is for: config.json's `role`, checked by every loader."""

FORMAT_ROLES: dict[str, str] = {
    "deformernet-keypoints": "keypoints",
    "deformernet-fpfh-mlp": "fpfh",
    "deformernet-ppo-her": "rl",
}
_LEGACY_ROLES = {"manipulation-point-regressor": "mp_regressor", "displacement": "deformernet"}
DEFORMERNET_FORMAT_ROLES = ("deformernet", "mp_regressor", "mp_predictor")
"""Roles stored in the DeformerNet checkpoint format (`FORMAT`); the first is the default."""

M = TypeVar("M", bound=torch.nn.Module)


def folder_role(config: Mapping[str, Any]) -> str | None:
    """A checkpoint config's role: its `role` field, or for folders written before the field
    existed, inferred from the format tag (a DeformerNet checkpoint without one: 'deformernet')."""
    role = config.get("role")
    if isinstance(role, str) and role:
        return _LEGACY_ROLES.get(role, role)
    fmt = config.get("format")
    if fmt == FORMAT:
        return "deformernet"
    return FORMAT_ROLES.get(fmt) if isinstance(fmt, str) else None


def check_role(
    config: Mapping[str, Any], expected: str | Sequence[str], where: str | os.PathLike[str]
) -> None:
    """Raise ValueError naming both roles when a folder made for one job is given to another.

    `expected` is one role or several accepted ones (the error names the first). A config with
    no role at all (not a folder this package writes) passes: the caller's format check names
    what is wrong with it."""
    accepted = (expected,) if isinstance(expected, str) else tuple(expected)
    role = folder_role(config)
    if role in accepted or role is None:
        return
    what = ROLES.get(role, "not a role this package knows")
    raise ValueError(
        f"{where}: this folder's role is {role!r} ({what}), but a {accepted[0]!r} folder "
        f"({ROLES[accepted[0]]}) is needed here"
    )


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


def resolve_checkpoint_dir(path: str | os.PathLike[str]) -> Path:
    """A checkpoint folder from a folder, its model.safetensors or its config.json path."""
    p = Path(path)
    if p.is_file() and p.name in (MODEL_FILE, CONFIG_FILE):
        p = p.parent
    if p.is_dir():
        return p
    old = p.parent / f".{p.name}.old"
    if old.is_dir():  # a crash between the two renames of replace_dir
        return old
    if p.exists():
        raise ValueError(f"{p}: expected a checkpoint folder or its {MODEL_FILE} / {CONFIG_FILE}")
    raise FileNotFoundError(f"{p}: no such checkpoint folder")


def resolve_run_dir(path: str | os.PathLike[str]) -> Path:
    """A checkpoint folder from itself, its files, or a training run folder (then its best/)."""
    p = Path(path)
    if p.is_dir() and not (p / MODEL_FILE).is_file() and (p / "best").is_dir():
        p = p / "best"
    return resolve_checkpoint_dir(p)


# -- the generic pair ------------------------------------------------------------------------------


def save_pretrained(
    directory: str | os.PathLike[str],
    tensors: Mapping[str, torch.Tensor],
    config: Mapping[str, Any],
    extra: Callable[[Path], None] | None = None,
) -> Path:
    """Write `tensors` (model.safetensors) and `config` (config.json) as one folder, atomically.

    `config` needs a `format` tag (also stored in the safetensors metadata, with
    `format_version` when the config has one) and a `role` from `ROLES`; `extra(tmp)` may add
    files (an optimizer state) before the folder is swapped in.
    """
    target = Path(directory)
    role = config.get("role")
    if role not in ROLES:
        raise ValueError(f"{target}: unknown checkpoint role {role!r}")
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


def read_pretrained_config(
    path: str | os.PathLike[str],
    fmt: str,
    roles: str | Sequence[str],
    what: str,
    version: int = 1,
) -> dict[str, Any]:
    """config.json of a folder, checked: its role is one of `roles` (else an error naming both),
    its format tag is `fmt` (else "not a `what` config") and its version not newer than ours."""
    directory = resolve_checkpoint_dir(path)
    cfg_path = directory / CONFIG_FILE
    config = load_json(cfg_path)
    if isinstance(config, dict):
        check_role(config, roles, directory)
    if not isinstance(config, dict) or config.get("format") != fmt:
        raise ValueError(f"{cfg_path}: not a {what} config (no format '{fmt}')")
    if int(config.get("format_version", -1)) > version:
        raise ValueError(
            f"{cfg_path}: checkpoint format version {config['format_version']} is newer than "
            f"this code reads ({version})"
        )
    return config


def from_pretrained(
    model_cls: Callable[[Any], M],
    config_cls: type,
    path: str | os.PathLike[str],
    fmt: str,
    roles: str | Sequence[str],
    what: str,
    version: int = 1,
) -> tuple[M, dict[str, Any]]:
    """Rebuild `model_cls(config_cls(**architecture))` from a folder and load its weights.

    The role, format and version are checked (`read_pretrained_config`), the architecture
    entry must fit `config_cls`, and the weights the model (`load_model_weights`); every
    failure is a ValueError naming the file.
    """
    directory = resolve_checkpoint_dir(path)
    config = read_pretrained_config(directory, fmt, roles, what, version)
    try:
        arch = from_dict(config_cls, config["architecture"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{directory / CONFIG_FILE}: bad architecture entry ({exc})") from exc
    model = model_cls(arch)
    load_model_weights(directory, model, fmt, what)
    return model, config


def load_model_weights(
    directory: str | os.PathLike[str],
    model: torch.nn.Module,
    fmt: str = FORMAT,
    what: str = "DeformerNet checkpoint",
) -> None:
    """Load a checkpoint folder's model.safetensors into `model` (cast to its dtypes).

    Foreign files (metadata format not `fmt`), missing or unexpected tensors, wrong shapes and
    non-finite values raise a ValueError naming the file.
    """
    weights_path = Path(directory) / MODEL_FILE
    tensors, meta = load_tensors(weights_path)
    if meta.get("format") != fmt:
        raise ValueError(f"{weights_path}: safetensors file is not a {what} file")
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"{weights_path}: weights do not match the architecture in {CONFIG_FILE} "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    for key, ref in expected.items():
        if tensors[key].shape != ref.shape:
            raise ValueError(
                f"{weights_path}: {key} has shape {tuple(tensors[key].shape)}, "
                f"expected {tuple(ref.shape)}"
            )
        if not torch.isfinite(tensors[key].float()).all():
            raise ValueError(f"{weights_path}: {key} contains NaN or infinity")
    model.load_state_dict({k: v.to(expected[k].dtype) for k, v in tensors.items()})


# -- DeformerNet-format folders (servo model, regressor, predictor) --------------------------------


def load_init_model(source: str | os.PathLike[str]) -> DeformerNet:
    """Weights to fine-tune from: a run folder, its best/ or last/, or `shipped:<name>` (a model
    under the package's assets/models); the caller adopts the returned model's architecture."""
    from deformernet.models.zoo import assets_dir  # zoo imports the simulator (mujoco)

    text = str(source)
    if text.startswith("shipped:"):
        text = str(assets_dir() / "models" / text.removeprefix("shipped:"))
    model, _ = load_checkpoint(resolve_run_dir(text), role=None)
    return model


def save_checkpoint(
    directory: str | os.PathLike[str],
    model: DeformerNet,
    info: Mapping[str, Any] | None = None,
    dtype: torch.dtype = torch.float32,
    optimizer: torch.optim.Optimizer | None = None,
    training_state: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint folder atomically; `info` goes into config.json (JSON-ready values).

    `dtype=torch.float16` writes a half-size copy for shipping; loading casts back to float32.
    With `optimizer` (and `training_state`) the folder can be resumed from.
    """
    state = {
        k: (v.to(dtype) if v.is_floating_point() else v) for k, v in model.state_dict().items()
    }
    config = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": type(model).__name__,
        "architecture": to_dict(model.cfg),
        "parameters": model.num_parameters,
        "dtype": str(dtype).removeprefix("torch."),
        **dict(info or {}),
    }
    config["role"] = folder_role(config) or "deformernet"

    def write_optimizer(tmp: Path) -> None:
        if optimizer is None:
            return
        tensors, opt_meta = _optimizer_to_safetensors(optimizer)
        save_tensors(tmp / OPTIMIZER_FILE, tensors, {"format": FORMAT + "-optimizer"})
        payload = {"optimizer": opt_meta, **dict(training_state or {})}
        atomic_write_text(tmp / STATE_FILE, json.dumps(to_dict(payload), indent=2) + "\n")

    return save_pretrained(directory, state, config, write_optimizer)


def read_checkpoint_config(path: str | os.PathLike[str], role: str | None = None) -> dict[str, Any]:
    """config.json of a checkpoint, checked to be ours (a clear error names the file if not);
    a folder of another role is named by its role (and `role`, the one wanted; None accepts
    every role of the DeformerNet format: servo model, regressor, predictor)."""
    return read_pretrained_config(
        path, FORMAT, role or DEFORMERNET_FORMAT_ROLES, "DeformerNet checkpoint", FORMAT_VERSION
    )


def load_checkpoint(
    path: str | os.PathLike[str],
    device: str | torch.device = "cpu",
    role: str | None = "deformernet",
) -> tuple[DeformerNet, dict[str, Any]]:
    """Rebuild the model from config.json and load its weights (cast to float32).

    Truncated, foreign or mismatched files raise ValueError naming the file; a folder whose
    role is not `role` (e.g. a manipulation-point regressor given as a servo model) too.
    `role=None` accepts both DeformerNet-architecture roles (export, fine-tuning).
    """
    roles = role or ("deformernet", REGRESSOR_ROLE)  # a predictor is not a DeformerNet
    model, config = from_pretrained(
        DeformerNet,
        DeformerNetConfig,
        path,
        FORMAT,
        roles,
        "DeformerNet checkpoint",
        FORMAT_VERSION,
    )
    return model.to(device), config


def load_mp_regressor(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[DeformerNet, dict[str, Any]]:
    """(model, config.json) of a `train-mp-regressor` run or checkpoint folder.

    A folder with another role (a servo model, a predictor, ...) is refused by name.
    """
    return load_checkpoint(resolve_run_dir(path), device, role=REGRESSOR_ROLE)


def export_checkpoint(
    src: str | os.PathLike[str], dst: str | os.PathLike[str], dtype: torch.dtype = torch.float16
) -> Path:
    """Copy a checkpoint's model and config (no optimizer) with weights stored as `dtype`.

    For shipping: float16 halves the file; `load_checkpoint` casts it back to float32.
    """
    model, config = load_checkpoint(src, role=None)
    skip = {"format", "format_version", "model", "architecture", "parameters", "dtype"}
    info = {k: v for k, v in config.items() if k not in skip}
    info["exported_from"] = str(resolve_checkpoint_dir(src))
    return save_checkpoint(dst, model, info, dtype=dtype)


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
    directory = resolve_checkpoint_dir(path)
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
    "DEFORMERNET_FORMAT_ROLES",
    "FORMAT",
    "FORMAT_ROLES",
    "FORMAT_VERSION",
    "MODEL_FILE",
    "OPTIMIZER_FILE",
    "ROLES",
    "STATE_FILE",
    "check_role",
    "export_checkpoint",
    "folder_role",
    "from_pretrained",
    "load_checkpoint",
    "load_init_model",
    "load_model_weights",
    "load_mp_regressor",
    "load_training_state",
    "read_checkpoint_config",
    "read_pretrained_config",
    "replace_dir",
    "resolve_checkpoint_dir",
    "resolve_run_dir",
    "save_checkpoint",
    "save_pretrained",
]
