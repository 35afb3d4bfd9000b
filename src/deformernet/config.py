"""Typed dataclass configs: JSON round-trip and the resolved-config file every run folder keeps.

Each stage defines its own config dataclass next to its code (e.g. `sim.objects.ObjectParams`);
where that code needs torch, the config lives in a torch-free `config` module of its package
(`models.config`, `training.config`, `evaluation.config`, `baselines.config`), so a command's
`--help` is instant. The CLI is generated from those dataclasses with tyro (`parse_command`).
This module holds only the shared machinery, so configs stay the single source of truth.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) dataclass; tuples become lists, paths strings."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {str(k): conv(x) for k, x in v.items()}
        if isinstance(v, Path):
            return str(v)
        if hasattr(v, "item") and callable(v.item):  # numpy scalars
            return v.item()
        return v

    return conv(cfg)


def _build(tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if value is None:
        return None
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value)
    if origin in (typing.Union, types.UnionType):
        for a in args:
            if a is type(None):
                continue
            try:
                return _build(a, value)
            except (TypeError, ValueError, KeyError):
                continue
        return value
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_build(args[0], v) for v in value)
        if args:
            return tuple(_build(a, v) for a, v in zip(args, value, strict=True))
        return tuple(value)
    if origin is list:
        return [_build(args[0], v) for v in value] if args else list(value)
    if origin is dict:
        return {k: _build(args[1], v) for k, v in value.items()} if args else dict(value)
    if tp is Path:
        return Path(value)
    if tp is float and isinstance(value, int):
        return float(value)
    return value


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Rebuild a dataclass from `to_dict` output; unknown keys are an error, not dropped."""
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown field(s) {sorted(unknown)}")
    kwargs = {k: _build(hints[k], v) for k, v in data.items()}
    return cls(**kwargs)


def parse_command(cls: type[T], argv: Sequence[str] | None, name: str) -> T:
    """Parse `deformernet NAME`'s config dataclass from `argv` (None: sys.argv[1:]) with tyro.

    The one place a command's parser is built: its usage line says `deformernet NAME` and its
    description is the class docstring, whether the command's own `main` parses (to run it) or
    the CLI does (for `--help`, without importing the code that runs the command).
    """
    import tyro  # ~0.1 s: paid by the commands, not by modules that only need the JSON helpers

    return tyro.cli(
        cls,
        args=None if argv is None else list(argv),
        prog=f"deformernet {name}",
        description=cls.__doc__,
    )


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Flush a folder's entries (a rename inside it) to disk; best effort where unsupported."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write a file so that readers see either the old or the new content, never a torn one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes 0600; results are meant to be shared
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Atomically write `obj` (a dataclass or JSON-ready value) as indented JSON."""
    data = to_dict(obj)
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def load_json(path: str | os.PathLike[str]) -> Any:
    """Read a JSON file with an error that names the file when it is missing or malformed."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def save_resolved_config(run_dir: str | os.PathLike[str], cfg: Any) -> Path:
    """Every run folder keeps the exact config it ran with, as `resolved_config.json`."""
    out = Path(run_dir) / "resolved_config.json"
    save_json(out, {"type": type(cfg).__name__, "config": to_dict(cfg)})
    return out
