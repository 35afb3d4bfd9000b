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


def write_csv(
    path: str | os.PathLike[str], rows: Sequence[dict[str, Any]], fields: Sequence[str]
) -> None:
    """Atomically write `rows` as a CSV with the header `fields` (other keys are left out).

    The one CSV writer of the package: training metrics and evaluation results alike, so a
    reader never sees a half-written table.
    """
    import csv
    import io

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields), extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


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


def save_resolved_config(
    run_dir: str | os.PathLike[str], cfg: Any, provenance: dict[str, Any] | None = None
) -> Path:
    """Every run folder keeps the exact config it ran with, as `resolved_config.json`.

    `provenance` (see `run_provenance`): how the run was started and on what hardware.
    """
    out = Path(run_dir) / "resolved_config.json"
    data: dict[str, Any] = {"type": type(cfg).__name__, "config": to_dict(cfg)}
    if provenance is not None:
        data["provenance"] = provenance
    save_json(out, data)
    return out


# -- provenance: what a run records about how and where it ran -------------------------------


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the second."""
    import datetime as _dt

    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def command_line(name: str, argv: Sequence[str] | None) -> str:
    """The command that started this process, as a shell line (for provenance records).

    `argv` is what the `deformernet NAME` entry received (the CLI passes its own arguments).
    With None it comes from sys.argv: `deformernet ...` when the CLI runs (it sets argv[0] to
    `deformernet NAME`), `torchrun ...` under torchrun, else sys.argv as it is (`python -m`,
    a script, pytest).
    """
    import shlex
    import sys

    if argv is not None:
        return shlex.join(["deformernet", *name.split(), *argv])
    prog = sys.argv[0] if sys.argv else ""
    if prog == f"deformernet {name}" or os.path.basename(prog) == "deformernet":
        return shlex.join(["deformernet", *sys.argv[1:]])  # the CLI (it renames argv[0])
    world = os.environ.get("WORLD_SIZE")
    if world is not None and "LOCAL_RANK" in os.environ:
        nproc = os.environ.get("LOCAL_WORLD_SIZE", world)
        return f"torchrun --nproc_per_node {nproc} " + shlex.join(sys.argv)
    return shlex.join(sys.argv)


def _cpu_model() -> str:
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def hardware_description(with_torch: bool = True) -> dict[str, Any]:
    """The machine a run used, without its host name: CPU model and cores, and with
    `with_torch` torch's version, its CPU threads and the CUDA devices (or "none")."""
    import platform

    hw: dict[str, Any] = {
        "cpu": _cpu_model(),
        "machine": platform.machine(),
        "cpu_cores": os.cpu_count(),
        "python": platform.python_version(),
    }
    if with_torch:
        import torch

        hw["torch"] = torch.__version__
        hw["torch_threads"] = torch.get_num_threads()
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        hw["cuda_device_count"] = n
        hw["cuda_devices"] = [torch.cuda.get_device_name(i) for i in range(n)] or "none"
    return hw


def hardware_summary(hw: dict[str, Any]) -> str:
    """One line for a model card: `CPU (arch), N CPU cores, torch V with T threads, GPU: ...`."""
    parts = [f"{hw.get('cpu', '?')} ({hw.get('machine', '?')}), {hw.get('cpu_cores')} CPU cores"]
    if "torch" in hw:
        parts.append(f"torch {hw['torch']} with {hw.get('torch_threads')} CPU threads")
        devices = hw.get("cuda_devices", "none")
        if isinstance(devices, list) and devices:
            names = sorted(set(devices))
            parts.append("GPU: " + ", ".join(f"{devices.count(d)} x {d}" for d in names))
        else:
            parts.append("GPU: none")
    return ", ".join(parts)
