"""Checkpoint folders of the baseline models: `model.safetensors` + `config.json`, no pickle.

The folders use the tensor I/O and role check of `models.checkpoint`; the baselines store other
tensors (PCA bases, actor and critic) under their own format tags, so a DeformerNet folder given
to `--fpfh-checkpoint` (or the other way round) fails clearly.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from deformernet.config import load_json
from deformernet.models.checkpoint import (
    FORMAT_ROLES,
    check_role,
    load_tensors,
    save_pretrained,
)

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


def write_folder(
    directory: str | os.PathLike[str],
    tensors: Mapping[str, torch.Tensor],
    config: Mapping[str, Any],
    fmt: str,
) -> Path:
    """Write tensors and a JSON config to `directory` atomically: `models.checkpoint`'s
    `save_pretrained` with this baseline's format tag and role."""
    payload = {"format": fmt, "role": FORMAT_ROLES[fmt], **dict(config)}
    return save_pretrained(directory, tensors, payload)


def resolve_model_dir(path: str | os.PathLike[str]) -> Path:
    """A model folder from itself, its files, or the run folder holding it as `model/`."""
    p = Path(path)
    if p.is_file() and p.name in (MODEL_FILE, CONFIG_FILE):
        return p.parent
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such checkpoint")
    if p.is_dir() and not (p / CONFIG_FILE).is_file() and (p / "model").is_dir():
        return p / "model"
    return p


def read_folder(
    directory: str | os.PathLike[str], fmt: str
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Tensors and config of a folder written by `write_folder` with the same format tag."""
    p = resolve_model_dir(directory)
    if not p.is_dir():
        raise FileNotFoundError(f"{p}: no such checkpoint folder")
    config = load_json(p / CONFIG_FILE)
    if isinstance(config, dict):
        check_role(config, FORMAT_ROLES[fmt], p)
    if not isinstance(config, dict) or config.get("format") != fmt:
        got = config.get("format") if isinstance(config, dict) else None
        raise ValueError(f"{p / CONFIG_FILE}: not a {fmt} folder (format {got!r})")
    path = p / MODEL_FILE
    tensors, meta = load_tensors(path)
    if meta.get("format") != fmt:
        raise ValueError(f"{path}: safetensors file is not a {fmt} file")
    for k, v in tensors.items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise ValueError(f"{path}: {k} contains NaN or infinity")
    return tensors, config
