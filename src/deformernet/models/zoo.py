"""Pretrained checkpoints shipped in the package (made by our own pipeline, see the README)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from deformernet.sim.objects import check_shape


def assets_dir() -> Path:
    return Path(str(resources.files("deformernet") / "assets"))


def asset_path(kind: str, shape: str, stiffness_kpa: int) -> Path:
    """Where an object type's shipped model of `kind` (models, keypoints, mp_regressor) lives."""
    return assets_dir() / kind / f"{shape}_{int(stiffness_kpa)}kpa"


def shipped_checkpoint(shape: str, stiffness_kpa: int, kind: str = "models") -> Path | None:
    """The shipped folder of `kind` for an object type, or None when none ships."""
    path = asset_path(kind, shape, stiffness_kpa)
    return path if (path / "model.safetensors").is_file() else None


def resolve_checkpoint(checkpoint: Path | None, shape: str, stiffness_kpa: int) -> Path:
    """`--checkpoint` when given, else the shipped model; a clear error when neither exists.

    Without a checkpoint, an unknown object type is named as such (not "no model ships")."""
    if checkpoint is not None:
        if not Path(checkpoint).exists():
            raise FileNotFoundError(f"{checkpoint}: no such checkpoint")
        return Path(checkpoint)
    check_shape(shape)
    shipped = shipped_checkpoint(shape, stiffness_kpa)
    if shipped is None:
        raise FileNotFoundError(
            f"no model ships for {shape} {stiffness_kpa} kPa; train one (`deformernet generate` "
            "then `deformernet train`) and pass --checkpoint RUN"
        )
    return shipped
