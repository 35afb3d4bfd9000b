"""Typed dataclass configs: JSON round-trip and the resolved-config file every run folder keeps.

Each stage defines its own config dataclass next to its code (e.g. `sim.objects.ObjectSpec`);
where that code needs torch, the config lives in a torch-free `config` module of its package
(`models.config`, `training.config`, `evaluation.config`, `baselines.config`), so a command's
`--help` is instant. The CLI is generated from those dataclasses with tyro (`parse_command`).
This module holds only the shared machinery, so configs stay the single source of truth.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import json
import math
import os
import sys
import tempfile
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

T = TypeVar("T")

Scale = Literal["default", "paper"]
"""An experiment's size (`--scale`): `default` runs in minutes on one CPU, `paper` at the
paper's sizes. Each command maps it to its own sizes (a table keyed by Scale, `scale_preset`)."""


def scale_preset(presets: Mapping[str, T], scale: str) -> T:
    """The sizes `presets` gives `scale`; an unknown scale is one error naming the choices."""
    if scale not in presets:
        raise ValueError(f"scale: unknown {scale!r}; choose one of {', '.join(presets)}")
    return presets[scale]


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
    """Rebuild a dataclass from `to_dict` output; unknown keys are an error, not dropped.

    A block nested without a prefix (`tyro.conf.OmitArgPrefixes`, e.g. a trainer's
    `schedule`) also takes its fields from the top level, the flat layout of a config without
    the block (`{"epochs": 3}` as `{"schedule": {"epochs": 3}}`).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    if set(data) - names:
        data = _nest_into_blocks(cls, data)
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown field(s) {sorted(unknown)}")
    kwargs = {k: _build(hints[k], v) for k, v in data.items()}
    return cls(**kwargs)


def _unprefixed_blocks(cls: type) -> dict[str, type]:
    """field -> dataclass of each block of `cls` nested without a prefix."""
    hints = typing.get_type_hints(cls)
    return {
        name: hints[name]
        for name, (omit, _) in _field_marks(cls).items()
        if omit and dataclasses.is_dataclass(hints.get(name))
    }


def _flat_names(cls: type) -> set[str]:
    """The keys `cls` takes at its top level: its fields and those of its unprefixed blocks."""
    names = {f.name for f in dataclasses.fields(cls)}
    for block in _unprefixed_blocks(cls).values():
        names |= _flat_names(block)
    return names


def _nest_into_blocks(cls: type, data: dict[str, Any]) -> dict[str, Any]:
    """`data` with the keys `cls` lacks moved into the unprefixed block that takes them, over
    that block's default in `cls` (a trainer's own schedule, say)."""
    own = {f.name: f for f in dataclasses.fields(cls)}
    out = {k: v for k, v in data.items() if k in own}
    stray = {k: v for k, v in data.items() if k not in own}
    for name, block in _unprefixed_blocks(cls).items():
        taken = {k: stray.pop(k) for k in list(stray) if k in _flat_names(block)}
        if taken:
            inner = out.get(name)
            out[name] = {**(inner if isinstance(inner, dict) else _default(own[name])), **taken}
    return {**out, **stray}


def _default(f: dataclasses.Field) -> dict[str, Any]:
    """A block field's default value as `to_dict` writes it ({} when it has none)."""
    if f.default_factory is not dataclasses.MISSING:
        return to_dict(f.default_factory())
    return to_dict(f.default) if dataclasses.is_dataclass(f.default) else {}


def parse_command(
    cls: type[T], argv: Sequence[str] | None, name: str, description: str | None = None
) -> T:
    """Parse `deformernet NAME`'s config dataclass from `argv` (None: sys.argv[1:]) with tyro,
    then check every option (`check_options`) before the command does any work.

    The one place a command's parser is built: its usage line says `deformernet NAME` and its
    description is the class docstring, whether the command's own `main` parses (to run it) or
    the CLI does (for `--help`, without importing the code that runs the command).
    """
    import tyro  # ~0.1 s: paid by the commands, not by modules that only need the JSON helpers

    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            cfg = tyro.cli(
                cls,
                args=None if argv is None else list(argv),
                prog=f"deformernet {name}",
                description=description or cls.__doc__,
            )
    except SystemExit as exc:
        if exc.code not in (0, None):  # a parse error: tyro's box as one line, exit 2
            print(f"deformernet {name}: error: {parse_error_line(captured.getvalue())}",
                  file=sys.stderr)  # fmt: skip
            raise SystemExit(2) from None
        sys.stderr.write(captured.getvalue())
        raise
    sys.stderr.write(captured.getvalue())  # warnings, if any, still reach the user
    check_options(cfg)
    return cfg


_BOX = " \t│┃║╭╮╰╯├┤─━═|"


def parse_error_line(text: str) -> str:
    """One line from tyro's error box: its message up to the first rule (the help that follows
    is what `--help` prints), without the box's title; 'Error parsing X: why' becomes 'X: why'."""
    body: list[str] = []
    for raw in text.splitlines():
        if raw.lstrip().startswith("╭"):  # the top border carries the title
            continue
        inner = raw.strip().strip("│┃║").strip()
        line = raw.strip(_BOX)
        if raw.lstrip().startswith(("├", "╰")) or (inner and set(inner) <= set("─━═ ")):
            if body:
                break
            continue
        if line:
            body.append(line)
    msg = " ".join(body).removeprefix("Error parsing ") or "could not parse the options"
    return f"{msg} (see --help)"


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


# -- option checks: every numeric and output-path option says what it accepts ----------------


@dataclasses.dataclass(frozen=True)
class Range:
    """What a numeric option (or each number of a tuple option) accepts.

    Bounds are inclusive (`ge`, `le`) or exclusive (`gt`, `lt`); the value must be finite unless
    `finite` is False. A range with no bound at all must say why (`reason`): the option takes
    any finite number (a coordinate, an offset).
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    finite: bool = True
    reason: str = ""

    def __post_init__(self) -> None:
        bounded = any(b is not None for b in (self.ge, self.gt, self.le, self.lt))
        if not bounded and not self.reason:
            raise ValueError("Range: give a bound, or say why the option is unbounded (reason)")

    def describe(self) -> str:
        """`>= 1`, `> 0`, `in [0, 1]`, `in (0, 180)` or `a finite number`."""
        low = (f"[{self.ge:g}" if self.ge is not None else None) or (
            f"({self.gt:g}" if self.gt is not None else None
        )
        high = (f"{self.le:g}]" if self.le is not None else None) or (
            f"{self.lt:g})" if self.lt is not None else None
        )
        if low and high:
            return f"in {low}, {high}"
        if low:
            return (">= " if low[0] == "[" else "> ") + low[1:]
        if high:
            return ("<= " if high[-1] == "]" else "< ") + high[:-1]
        return "a finite number"

    def accepts(self, v: float) -> bool:
        if isinstance(v, bool) or not isinstance(v, int | float):
            return False
        if math.isnan(v) or (self.finite and math.isinf(v)):
            return False
        return (
            (self.ge is None or v >= self.ge)
            and (self.gt is None or v > self.gt)
            and (self.le is None or v <= self.le)
            and (self.lt is None or v < self.lt)
        )


def unbounded(reason: str) -> Range:
    """Any finite number, for the `reason` given (e.g. "a world coordinate")."""
    return Range(reason=reason)


POSITIVE = Range(gt=0)
NON_NEGATIVE = Range(ge=0)
COUNT = Range(ge=1)
"""A whole number of things or steps, at least one."""
FRACTION = Range(ge=0, le=1)
SEED = Range(ge=0, le=2**32 - 1)
"""numpy's and torch's seeds: a non-negative 32-bit integer."""
COORDINATE = unbounded("a position in metres, anywhere in the frame")


@dataclasses.dataclass(frozen=True)
class OutputPath:
    """An option naming a file or folder the command writes: checked before any work starts."""

    kind: typing.Literal["dir", "file"] = "dir"
    suffixes: tuple[str, ...] = ()


OUT_DIR = OutputPath("dir")
OUT_FILE = OutputPath("file")

OptionCheck = Range | OutputPath


def _class_key(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


@functools.cache
def _annotated_checks(cls: type) -> dict[str, OptionCheck]:
    """field -> the Range or OutputPath in its `Annotated[...]` type, for the fields `cls`
    declares itself. An annotation that cannot be evaluated is an error, not a lost check."""
    own = cls.__dict__.get("__annotations__", {})
    if not any("Annotated" in str(tp) for tp in own.values()):
        return {}
    try:
        hints = typing.get_type_hints(cls, include_extras=True)
    except (NameError, TypeError) as exc:
        raise TypeError(f"{_class_key(cls)}: cannot read its field types ({exc})") from exc
    out: dict[str, OptionCheck] = {}
    for name in own:
        tp = hints.get(name)
        if typing.get_origin(tp) is typing.Annotated:
            checks = [m for m in typing.get_args(tp)[1:] if isinstance(m, Range | OutputPath)]
            if len(checks) > 1:
                raise TypeError(f"{_class_key(cls)}.{name}: more than one option check")
            if checks:
                out[name] = checks[0]
    return out


def declared_check(cls: type, name: str) -> OptionCheck | None:
    """The check declared for field `name` of `cls` (or of the base class declaring it), in
    the field's type: `max_steps: Annotated[int, COUNT] = 20`."""
    for klass in cls.__mro__:
        if dataclasses.is_dataclass(klass):
            check = _annotated_checks(klass).get(name)
            if check is not None:
                return check
    return None


def _option_name(prefix: str, name: str, positional: bool) -> str:
    flag = name.replace("_", "-")
    if positional:
        return flag.upper()
    return f"--{prefix}{flag}"


def _field_marks(cls: type) -> dict[str, tuple[bool, bool]]:
    """field -> (its options drop the prefix, it is positional), from tyro's markers."""
    import tyro  # the configs are tyro configs: their annotations already need it

    try:
        hints = typing.get_type_hints(cls, include_extras=True)
    except (NameError, TypeError):  # an annotation that cannot be evaluated: no markers
        return {}
    marks = {}
    for name, tp in hints.items():
        extras = typing.get_args(tp)[1:] if typing.get_origin(tp) is typing.Annotated else ()
        marks[name] = (
            any(m is tyro.conf.OmitArgPrefixes for m in extras),
            any(m is tyro.conf.Positional for m in extras),
        )
    return marks


def _numbers(value: Any) -> list[Any] | None:
    """The numbers of a numeric option's value (one, or those of a (nested) tuple)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        return [value]
    if isinstance(value, tuple | list):
        out: list[Any] = []
        for v in value:
            inner = _numbers(v)
            if inner is None:
                return None
            out += inner
        return out
    return None


def _check_range(option: str, value: Any, rng: Range) -> str | None:
    numbers = _numbers(value)
    if numbers is None:
        return None  # not a number (a None default, a string alternative)
    bad = [v for v in numbers if not rng.accepts(v)]
    if not bad:
        return None
    desc = rng.describe()
    if rng.finite and desc != "a finite number" and isinstance(bad[0], float):
        desc = f"finite and {desc}" if math.isinf(bad[0]) else desc
    if isinstance(value, tuple | list):
        return f"{option}: every number must be {desc}, got {bad[0]!r} in {_show(value)}"
    return f"{option}: must be {desc}, got {value!r}"


def _show(value: Any) -> str:
    return " ".join(_show(v) if isinstance(v, tuple | list) else repr(v) for v in value)


def _probe_writable(folder: Path) -> str | None:
    """Why nothing can be created in the existing `folder`, or None: creates and removes an
    empty folder there (permission bits say nothing for root, /proc or a read-only mount)."""
    try:
        os.rmdir(tempfile.mkdtemp(dir=folder, prefix=".deformernet-probe-"))
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return None


def _writable_ancestor(path: Path, option: str) -> None:
    """The nearest existing folder above `path` must be a folder something can be made in."""
    for parent in path.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"{option}: {path}: {parent} is a file, not a folder")
            why = _probe_writable(parent)
            if why is not None:
                raise ValueError(f"{option}: {path}: cannot create it in {parent} ({why})")
            return


def check_output_dir(path: str | os.PathLike[str], option: str = "--out") -> Path:
    """An output folder that can be created or written, checked before any work starts."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise ValueError(f"{option}: {p} exists and is a file, not a folder (choose another)")
        why = _probe_writable(p)
        if why is not None:
            raise ValueError(f"{option}: {p} is not writable ({why})")
        return p
    _writable_ancestor(p, option)
    return p


def check_output_file(
    path: str | os.PathLike[str], option: str = "--out", suffixes: tuple[str, ...] = ()
) -> Path:
    """An output file whose folder can be created or written (and with one of `suffixes`)."""
    p = Path(path)
    if suffixes and p.suffix.lower() not in suffixes:
        raise ValueError(f"{option}: {p} must end in {' or '.join(suffixes)}")
    if p.is_dir():
        raise ValueError(f"{option}: {p} is a folder, a file name is needed")
    if p.exists() and not os.access(p, os.W_OK):
        raise ValueError(f"{option}: {p} exists and is not writable")
    check_output_dir(p.parent if str(p.parent) else Path("."), option)
    return p


def _check_output(option: str, value: Any, out: OutputPath) -> str | None:
    try:
        if out.kind == "dir":
            check_output_dir(value, option)
        else:
            check_output_file(value, option, out.suffixes)
    except ValueError as exc:
        return str(exc)
    return None


def check_options(cfg: Any, prefix: str = "") -> None:
    """Apply every declared option check of `cfg` (nested configs included); raise ValueError
    with one line naming the first bad option as typed, e.g.
    `--servo.max-steps: must be >= 1, got 0`."""
    errors = option_errors(cfg, prefix)
    if errors:
        raise ValueError(errors[0])


def declared_options(cfg: Any, prefix: str = "") -> list[tuple[str, Any, OptionCheck, type, str]]:
    """(option as typed, value, check, owner class, field) of every checked option of `cfg`,
    nested configs included (their options named as tyro names them)."""
    out: list[tuple[str, Any, OptionCheck, type, str]] = []
    cls = type(cfg)
    marks = _field_marks(cls)
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        omit, positional = marks.get(f.name, (False, False))
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            sub = prefix if omit else f"{prefix}{f.name.replace('_', '-')}."
            out += declared_options(value, sub)
            continue
        check = declared_check(cls, f.name)
        if check is not None:
            out.append((_option_name(prefix, f.name, positional), value, check, cls, f.name))
    return out


def option_errors(cfg: Any, prefix: str = "") -> list[str]:
    """Every failed option check of `cfg`, one line each (see `check_options`)."""
    errors = []
    for option, value, check, _, _ in declared_options(cfg, prefix):
        if value is None:
            continue
        if isinstance(check, Range):
            msg = _check_range(option, value, check)
        else:
            msg = _check_output(option, value, check)
        if msg:
            errors.append(msg)
    return errors


TARGET_VERTICES = Range(ge=50, le=20000)
"""The mesher's resolution range (vertices), as `sim.objects.ObjectSpec.validate` checks it."""
STIFFNESS_KPA = Range(gt=0, le=1000)
"""A stiffness class (kPa); which classes exist is checked where the class is used."""
TIME_S = Range(gt=0, le=1e6)
"""A time limit or duration (s)."""
EPOCHS = Range(ge=1, le=1_000_000)
LEARNING_RATE = Range(gt=0, le=10)
THREADS = Range(ge=1, le=4096)
