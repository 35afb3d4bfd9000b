"""`PretrainedModel`: the one base of every model that is saved to and loaded from a folder.

In the spirit of LeRobot's `PreTrainedPolicy`: a model type is a subclass that declares, as
class attributes, everything that identifies its folders,

    @register_pretrained
    class MPPredictor(PretrainedModel):
        config_class = MPPredictorConfig     # the architecture dataclass (config.json)
        role = "mp_predictor"                # what the folder is for (config.json `role`)
        format = "deformernet-checkpoint"    # format tag (config.json and safetensors metadata)
        format_version = 1
        description = "a dense manipulation-point predictor (`deformernet train-mp-predictor`)"
        shipped = "mp_predictor"             # its folder under the package's assets/

and inherits the pair

    model = MPPredictor.from_pretrained("shipped:generalist")  # or a run folder, best/, ...
    model.save_pretrained("runs/p/best", info={"epoch": 3})

`register_pretrained` puts the class into `PRETRAINED` (role -> class), the one registry;
`PretrainedModel.from_pretrained(spec)` called on the base itself builds whichever registered
type the folder's role names. Baselines register their own classes when their module is
imported (models/ never imports the layers above it).

A folder is `model.safetensors` + `config.json`, written atomically, never pickled (the I/O
and `resolve_pretrained`, which turns `shipped:<name>`, run folders and model folders into a
model folder, are in `models.checkpoint`).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import torch
from torch import nn

from deformernet.config import from_dict, load_json, to_dict
from deformernet.models.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    load_tensors,
    optimizer_writer,
    resolve_pretrained,
    write_folder,
)

P = TypeVar("P", bound="PretrainedModel")

PRETRAINED: dict[str, type[PretrainedModel]] = {}
"""Every registered model type by its role (config.json `role`)."""

_BUILTIN_MODULES = (
    "deformernet.models.deformernet",
    "deformernet.models.mp_predictor",
    "deformernet.models.keypoints",
)
"""The models/ modules whose types `PretrainedModel.from_pretrained` may need to build."""

IDENTITY_KEYS = ("format", "format_version", "role", "model", "architecture")
"""config.json entries `save_pretrained` writes from the class; `info` may not set them."""


def register_pretrained(cls: type[P]) -> type[P]:
    """Class decorator: add a `PretrainedModel` subclass to `PRETRAINED` under its role."""
    for attr in ("config_class", "role", "format", "description"):
        if attr not in vars(cls):
            raise TypeError(f"{cls.__name__}: a registered model declares its own `{attr}`")
    known = PRETRAINED.get(cls.role)
    if known is not None and known.__qualname__ != cls.__qualname__:
        raise ValueError(f"role {cls.role!r}: already registered by {known.__name__}")
    PRETRAINED[cls.role] = cls
    return cls


def _import_builtin() -> None:
    for module in _BUILTIN_MODULES:
        importlib.import_module(module)


def pretrained_class(role: str) -> type[PretrainedModel]:
    """The registered class of `role` (the models/ types are imported on first use)."""
    if role not in PRETRAINED:
        _import_builtin()
    try:
        return PRETRAINED[role]
    except KeyError:
        raise ValueError(
            f"unknown model role {role!r}; known: {', '.join(sorted(PRETRAINED))}"
        ) from None


def _describe(role: str) -> str:
    cls = PRETRAINED.get(role)
    return cls.description if cls is not None else "a model type not loaded here"


class PretrainedModel(nn.Module):
    """Base of every saved model: its identity as class attributes, `from_pretrained` /
    `save_pretrained` inherited. Subclasses build their layers from `self.cfg`."""

    config_class: ClassVar[type]
    """the architecture dataclass, stored as config.json's `architecture`"""
    role: ClassVar[str]
    """what a folder of this type is for; loaders refuse folders of another role by name"""
    format: ClassVar[str]
    """format tag of config.json and of the safetensors metadata"""
    format_version: ClassVar[int] = 1
    """newest format version this code reads and the one it writes"""
    description: ClassVar[str]
    """one line naming the type and the command that trains it (used in errors)"""
    shipped: ClassVar[str | None] = None
    """folder under the package's assets/ holding the shipped models (`shipped:<name>`)"""

    info: dict[str, Any]
    """config.json of the folder the model was loaded from (empty for a new model)"""

    def __init__(self, cfg: Any = None) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else self.config_class()
        self.info = {}

    @property
    def num_parameters(self) -> int:
        """Trainable parameters, each counted once (a shared module counts once)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    # -- hooks for types whose tensors are not their plain state_dict --------------------------

    def tensors_to_save(self) -> dict[str, torch.Tensor]:
        """What model.safetensors holds (default: the state_dict)."""
        return dict(self.state_dict())

    def load_saved_tensors(self, tensors: Mapping[str, torch.Tensor], where: Path) -> None:
        """Load model.safetensors' tensors (cast to the model's dtypes); missing or unexpected
        names, wrong shapes and non-finite values raise a ValueError naming `where`."""
        expected = self.state_dict()
        missing = sorted(set(expected) - set(tensors))
        unexpected = sorted(set(tensors) - set(expected))
        if missing or unexpected:
            raise ValueError(
                f"{where}: weights do not match the architecture in {CONFIG_FILE} "
                f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
            )
        for key, ref in expected.items():
            if tensors[key].shape != ref.shape:
                raise ValueError(
                    f"{where}: {key} has shape {tuple(tensors[key].shape)}, "
                    f"expected {tuple(ref.shape)}"
                )
            if tensors[key].is_floating_point() and not torch.isfinite(tensors[key]).all():
                raise ValueError(f"{where}: {key} contains NaN or infinity")
        self.load_state_dict({k: v.to(expected[k].dtype) for k, v in tensors.items()})

    # -- the pair ------------------------------------------------------------------------------

    def save_pretrained(
        self,
        directory: str | os.PathLike[str],
        info: Mapping[str, Any] | None = None,
        dtype: torch.dtype | None = None,
        optimizer: torch.optim.Optimizer | None = None,
        training_state: Mapping[str, Any] | None = None,
    ) -> Path:
        """Write the folder atomically: model.safetensors (float32 tensors as `dtype` when
        given: float16 halves a shipped copy, loading casts back) and config.json (the class's
        identity, the architecture, then `info`, JSON-ready values). With `optimizer` (and
        `training_state`) the folder can be resumed from."""
        clash = sorted(set(info or {}) & set(IDENTITY_KEYS))
        if clash:
            raise ValueError(f"{directory}: info may not set {clash} (the class declares them)")
        tensors = {
            k: (v.to(dtype) if dtype is not None and v.dtype == torch.float32 else v)
            for k, v in self.tensors_to_save().items()
        }
        config = {
            "format": self.format,
            "format_version": self.format_version,
            "role": self.role,
            "model": type(self).__name__,
            "architecture": to_dict(self.cfg),
            "parameters": self.num_parameters,
            "dtype": str(dtype or torch.float32).removeprefix("torch."),
            **dict(info or {}),
        }
        extra = optimizer_writer(self.format, optimizer, training_state) if optimizer else None
        return write_folder(directory, tensors, config, extra)

    @classmethod
    def from_model(cls: type[P], source: PretrainedModel) -> P:
        """A new model of this type with `source`'s architecture and weights (fine-tuning one
        type from another of the same architecture, e.g. a regressor from a servo model)."""
        if not isinstance(source.cfg, cls.config_class):
            raise ValueError(
                f"{source.info.get('role', type(source).__name__)!r} weights do not fit "
                f"{cls.__name__}: architecture {type(source.cfg).__name__}, need "
                f"{cls.config_class.__name__}"
            )
        model = cls(source.cfg)
        model.load_state_dict(source.state_dict())
        return model

    @classmethod
    def from_pretrained(
        cls: type[P],
        spec: str | os.PathLike[str],
        device: str | torch.device = "cpu",
        roles: Sequence[str] | None = None,
    ) -> P:
        """The model `spec` names (`resolve_pretrained`: `shipped:<name>`, a run folder, its
        best/ or last/, a model folder or one of its files), in eval mode on `device`, its
        config.json as `.info`.

        The folder's role must be one of `roles` (default: this class's; on the base class:
        any registered role), else a ValueError names both; a foreign format, a newer format
        version, a bad architecture entry or damaged weights are ValueErrors naming the file.
        """
        if roles is None and cls is PretrainedModel:
            _import_builtin()
            roles = tuple(PRETRAINED)
        elif roles is None:
            roles = (cls.role,)
        classes = [pretrained_class(r) for r in roles]
        directory = resolve_pretrained(spec, [c.shipped for c in classes if c.shipped])
        config = read_pretrained_config(directory, roles)
        target = pretrained_class(config["role"])
        try:
            arch = from_dict(target.config_class, config["architecture"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{directory / CONFIG_FILE}: bad architecture entry ({exc})") from exc
        model = target(arch)
        weights = directory / MODEL_FILE
        tensors, meta = load_tensors(weights)
        if meta.get("format") != target.format:
            raise ValueError(f"{weights}: safetensors file is not a {target.format} file")
        model.load_saved_tensors(tensors, weights)
        model.info = config
        return model.to(device).eval()


def read_pretrained_config(
    directory: str | os.PathLike[str], roles: Sequence[str] | None = None
) -> dict[str, Any]:
    """config.json of a model folder, checked: a registered role among `roles` (None: any;
    else an error naming both roles), that role's format tag and a version not newer."""
    cfg_path = Path(directory) / CONFIG_FILE
    config = load_json(cfg_path)
    role = config.get("role") if isinstance(config, dict) else None
    if not isinstance(role, str):
        raise ValueError(f"{cfg_path}: not a model config of this package (no `role` entry)")
    accepted = tuple(roles) if roles is not None else None
    if accepted is not None and role not in accepted:
        raise ValueError(
            f"{directory}: this folder's role is {role!r} ({_describe(role)}), but a "
            f"{accepted[0]!r} folder ({_describe(accepted[0])}) is needed here"
        )
    cls = pretrained_class(role)
    if config.get("format") != cls.format:
        raise ValueError(f"{cfg_path}: not a {cls.format} config (format {config.get('format')!r})")
    if int(config.get("format_version", -1)) > cls.format_version:
        raise ValueError(
            f"{cfg_path}: checkpoint format version {config['format_version']} is newer than "
            f"this code reads ({cls.format_version})"
        )
    return config


__all__ = [
    "IDENTITY_KEYS",
    "PRETRAINED",
    "PretrainedModel",
    "pretrained_class",
    "read_pretrained_config",
    "register_pretrained",
]
