"""The option checks: every numeric and output option of every command says what it accepts,
and one pass (`config.check_options`) applies them right after parsing."""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Annotated

import pytest

from deformernet.cli import COMMANDS, command_config
from deformernet.config import (
    COUNT,
    OutputPath,
    Range,
    check_options,
    declared_check,
    option_errors,
    parse_command,
    unbounded,
)


def _is_numeric(tp: typing.Any) -> bool:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Annotated:
        return _is_numeric(args[0])
    if tp in (int, float):
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_is_numeric(a) for a in args if a is not type(None))
    if origin is tuple:
        return any(_is_numeric(a) for a in args if a is not Ellipsis)
    return False


def _nested(tp: typing.Any) -> list[type]:
    """The config dataclasses a field's annotation holds (unions and markers unwrapped)."""
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return [tp]
    return [c for a in typing.get_args(tp) for c in _nested(a)]


def numeric_fields(cls: type, seen: set[type] | None = None) -> list[tuple[type, str]]:
    """(class, field) of every int/float (or tuple of them) field reachable from `cls`."""
    seen = set() if seen is None else seen
    if cls in seen:
        return []
    seen.add(cls)
    hints = typing.get_type_hints(cls, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        inner = _nested(hints[f.name])
        if inner:
            for c in inner:
                out += numeric_fields(c, seen)
        elif _is_numeric(hints[f.name]):
            out.append((cls, f.name))
    return out


def test_every_command_has_a_config_class():
    for name in COMMANDS:
        assert dataclasses.is_dataclass(command_config(name)), name


def test_every_numeric_option_of_every_command_declares_a_range():
    missing = []
    for name in COMMANDS:
        for cls, field in numeric_fields(command_config(name)):
            if not isinstance(declared_check(cls, field), Range):
                missing.append(f"{name}: {cls.__module__}.{cls.__qualname__}.{field}")
    assert not sorted(set(missing)), "\n".join(sorted(set(missing)))


OUTPUT_FIELDS = ("out", "view_out", "picture", "dest")


def test_every_output_option_is_checked_as_a_path():
    missing = []
    for name in COMMANDS:
        cls = command_config(name)
        for f in dataclasses.fields(cls):
            if f.name in OUTPUT_FIELDS and not isinstance(declared_check(cls, f.name), OutputPath):
                missing.append(f"{name}: --{f.name}")
    assert not missing, missing


def test_a_range_without_bounds_must_give_a_reason():
    with pytest.raises(ValueError, match="reason"):
        Range()
    assert unbounded("a coordinate").accepts(-1e6)
    assert not unbounded("a coordinate").accepts(float("nan"))


def test_a_fields_check_sits_in_its_type_and_subclasses_inherit_it():
    @dataclasses.dataclass
    class Base:
        n: Annotated[int, COUNT] = 1
        label: str = "x"

    @dataclasses.dataclass
    class Child(Base):
        m: Annotated[float, Range(ge=0, le=1), "other metadata"] = 0.5

    assert declared_check(Child, "n") is COUNT
    assert declared_check(Child, "m") == Range(ge=0, le=1)
    assert declared_check(Child, "label") is None
    assert "--m: must be in [0, 1], got 2" in option_errors(Child(m=2.0))[0]


def test_two_checks_on_one_field_are_an_error():
    @dataclasses.dataclass
    class Cfg:
        n: Annotated[int, COUNT, Range(ge=2)] = 2

    with pytest.raises(TypeError, match="more than one option check"):
        declared_check(Cfg, "n")


@pytest.mark.parametrize(
    "command, argv, message",
    [
        ("servo", ["--servo.max-steps", "0"], "--servo.max-steps: must be >= 1, got 0"),
        ("servo", ["--servo.max-steps", "-3"], "--servo.max-steps: must be >= 1, got -3"),
        ("demo", ["--servo.max-steps", "0"], "--servo.max-steps: must be >= 1, got 0"),
        (
            "evaluate generalization",
            ["--servo.max-steps", "0"],
            "--servo.max-steps: must be >= 1, got 0",
        ),
        ("servo", ["--servo.success-chamfer-paper", "-1"], "--servo.success-chamfer-paper: "),
        ("demo", ["--servo.success-chamfer-paper", "nan"], "--servo.success-chamfer-paper: "),
        ("demo", ["--servo.success-chamfer-paper", "1e9"], "--servo.success-chamfer-paper: "),
        ("servo", ["--servo.max-action", "0"], "--servo.max-action: must be in (0, "),
        ("demo", ["--seed", "-1"], "--seed: must be in [0, "),
        ("demo", ["--mp-top-m", "0"], "--mp-top-m: must be >= 1, got 0"),
        (
            "demo",
            ["--world.scene.camera.position", "nan", "0", "0"],
            "--world.scene.camera.position: every number must be a finite number, got nan",
        ),
        (
            "servo",
            ["--world.scene.camera.target", "0", "inf", "0"],
            "--world.scene.camera.target: every number must be a finite number, got inf",
        ),
        (
            "demo",
            ["--world.scene.camera.matrix", *(["nan"] + ["0"] * 15)],
            "--world.scene.camera.matrix: every number must be a finite number, got nan",
        ),
        ("data show", ["x.npz", "--pairs", "0"], "--pairs: must be >= 1, got 0"),
    ],
)
def test_bad_option_values_are_refused_in_one_line_naming_the_option(command, argv, message):
    with pytest.raises(ValueError) as info:
        parse_command(command_config(command), argv, command)
    text = str(info.value)
    assert text.startswith(message), text
    assert "\n" not in text


@pytest.mark.parametrize("command", ["servo", "evaluate generalization", "train", "demo"])
def test_an_output_folder_that_cannot_be_created_is_refused_before_any_work(command):
    argv = ["--out", "/proc/x"] + (["--data", "d"] if command == "train" else [])
    with pytest.raises(ValueError, match=r"^--out: /proc/x: cannot create it in /proc"):
        parse_command(command_config(command), argv, command)


def test_the_cli_refuses_a_bad_option_before_the_command_runs(capsys, monkeypatch):
    from deformernet import cli

    def never(argv):
        raise AssertionError("the command ran")

    monkeypatch.setattr(
        "deformernet.evaluation.generalization.run_generalization", never, raising=True
    )
    assert cli.main(["evaluate", "generalization", "--servo.max-steps", "0"]) == 1
    err = capsys.readouterr().err
    assert err.strip() == (
        "deformernet evaluate generalization: error: --servo.max-steps: must be >= 1, got 0"
    )


def test_defaults_of_every_command_pass_the_checks(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in COMMANDS:
        cls = command_config(name)
        required = {
            f.name
            for f in dataclasses.fields(cls)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        }
        kwargs = {k: Path(k) for k in required}
        try:
            cfg = cls(**kwargs)
        except (TypeError, ValueError):
            continue  # required fields that are not paths: covered by the fuzz suite's argv
        check_options(cfg)


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["evaluate", "generalization", "--seed", "nan"], "--seed: invalid literal"),
        (["demo", "--bogus", "1"], "Unrecognized options: --bogus"),
        (["train-keypoints", "--data", "d", "--out", "o", "--model.num-keypoints", "0"],
         "num_keypoints: must be >= 1, got 0"),
    ],
)  # fmt: skip
def test_a_value_the_parser_refuses_is_one_line_and_exit_2(argv, says, capsys):
    from deformernet.cli import main

    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0] and err[0].startswith("deformernet ")
