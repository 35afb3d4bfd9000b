"""Pretrained checkpoints shipped in the package (made by our own pipeline, see the README)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def assets_dir() -> Path:
    return Path(str(resources.files("deformernet") / "assets"))


def shipped_checkpoint(shape: str, stiffness_kpa: int) -> Path | None:
    """The shipped model folder for an object type, or None when none ships."""
    path = assets_dir() / "models" / f"{shape}_{int(stiffness_kpa)}kpa"
    return path if (path / "model.safetensors").is_file() else None


def resolve_checkpoint(checkpoint: Path | None, shape: str, stiffness_kpa: int) -> Path:
    """`--checkpoint` when given, else the shipped model; a clear error when neither exists."""
    if checkpoint is not None:
        if not Path(checkpoint).exists():
            raise FileNotFoundError(f"{checkpoint}: no such checkpoint")
        return Path(checkpoint)
    shipped = shipped_checkpoint(shape, stiffness_kpa)
    if shipped is None:
        raise FileNotFoundError(
            f"no model ships for {shape} {stiffness_kpa} kPa; train one (`deformernet generate` "
            "then `deformernet train`) and pass --checkpoint RUN"
        )
    return shipped
