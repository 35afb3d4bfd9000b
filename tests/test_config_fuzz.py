"""Fuzzing the option checks: for every command, hypothesis draws values for its numeric and
output-path options (out of range, NaN, inf, negative, huge, and valid ones) and parses them as
the command does (`parse_command`: tyro, then `check_options`). Each outcome must be a parsed
config whose values the declared checks accept, a one-line ValueError naming the option (the
CLI prints it as one line and exits 1), or tyro's own refusal (a non-zero SystemExit); never
another exception and never a refused value parsed without error.

Cheap by design: nothing runs, only the parse. The default profile draws a few hundred cases
(under a minute); `pytest -m slow` runs the larger profile.
"""

from __future__ import annotations

import typing
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deformernet.cli import COMMANDS, command_config
from deformernet.config import OutputPath, Range, declared_options, parse_command

REQUIRED = {
    "adapt": ["--out", "{tmp}/adapt"],
    "generate": ["--out", "{tmp}/gen"],
    "data show": ["{tmp}/data"],
    "train": ["--data", "{tmp}/data", "--out", "{tmp}/run"],
    "evaluate model": ["--data", "{tmp}/data"],
    "train-keypoints": ["--data", "{tmp}/data", "--out", "{tmp}/run"],
    "train-mp-regressor": ["--data", "{tmp}/data", "--out", "{tmp}/run"],
    "train-mp-predictor": ["--data", "{tmp}/data", "--out", "{tmp}/run"],
    "select-mp": ["--initial", "{tmp}/a.ply", "--goal", "{tmp}/b.ply"],
    "train-fpfh": ["--data", "{tmp}/data", "--out", "{tmp}/run"],
    "train-rl": ["--out", "{tmp}/run"],
    "predict": ["--current", "{tmp}/a.ply", "--goal", "{tmp}/b.ply"],
    "calibrate": ["--pairs", "{tmp}/pairs.json"],
    "export-model": ["--run", "{tmp}/run"],
}
"""The arguments each command requires (paths are not read by the parse)."""

SHARED = Path("/tmp") / "deformernet-fuzz"


def _arity(cls: type, field: str) -> int | None:
    """How many numbers the option takes (None: not a flat number or tuple of numbers)."""
    tp = typing.get_type_hints(cls)[field]
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) in (typing.Union, __import__("types").UnionType):
        tp = args[0]
        args = list(typing.get_args(tp))
    if tp in (int, float):
        return 1
    if typing.get_origin(tp) is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return 3 if args[0] in (int, float) else None
        return len(args) if all(a in (int, float) for a in args) else None
    return None


def _table() -> list[tuple[str, str, object, int]]:
    """(command, option, check, arity) of every fuzzable option of every command."""
    rows = []
    for name in COMMANDS:
        cls = command_config(name)
        argv = [a.format(tmp=SHARED) for a in REQUIRED.get(name, [])]
        cfg = parse_command(cls, argv, name)
        for option, _, check, owner, field in declared_options(cfg):
            if option.isupper():  # positional
                continue
            arity = 1 if isinstance(check, OutputPath) else _arity(owner, field)
            if arity is not None:
                rows.append((name, option, check, arity))
    return rows


SHARED.mkdir(parents=True, exist_ok=True)
(SHARED / "a-file").write_text("x")
TABLE = _table()
BAD_PATHS = ["/proc/deformernet/x", str(SHARED / "a-file" / "below"), "/proc/x"]
GOOD_PATHS = [str(SHARED / "out" / "deep" / "er"), str(SHARED / "o.png")]

numbers = st.one_of(
    st.sampled_from([0, -1, -3, 1, 2, 0.5, -0.5, 1e9, -1e9, 1e300, 2**40]),
    st.sampled_from(["nan", "inf", "-inf", "1e400", "-0"]),
    st.integers(-(2**63), 2**63),
    st.floats(allow_nan=True, allow_infinity=True),
)


def _text(v: object) -> str:
    return repr(v) if isinstance(v, float) else str(v)


@st.composite
def cases(draw):
    name, option, check, arity = draw(st.sampled_from(TABLE))
    if isinstance(check, OutputPath):
        values = [draw(st.sampled_from(BAD_PATHS + GOOD_PATHS))]
    else:
        values = [_text(draw(numbers)) for _ in range(arity)]
    return name, option, check, values


def _accepted(check: Range, texts: list[str], parsed: object) -> bool:
    nums = parsed if isinstance(parsed, tuple | list) else [parsed]
    return all(check.accepts(v) for v in nums)


def _run(case) -> str:
    name, option, check, values = case
    argv = [a.format(tmp=SHARED) for a in REQUIRED.get(name, [])] + [option, *values]
    try:
        cfg = parse_command(command_config(name), argv, name)
    except SystemExit as exc:  # tyro refused the text itself (e.g. 'nan' for an integer)
        assert exc.code not in (0, None), f"{name} {argv}: tyro exited 0"
        return "tyro"
    except ValueError as exc:
        text = str(exc)
        assert "\n" not in text, f"{name} {argv}: not one line: {text!r}"
        assert text.startswith(f"{option}:") or text.startswith("camera."), (name, argv, text)
        if isinstance(check, Range):
            parsed = [_parse_number(v) for v in values]
            assert not all(check.accepts(v) for v in parsed if v is not None), (name, argv, text)
        return "refused"
    value = _value_of(cfg, option)
    if isinstance(check, Range):
        assert _accepted(check, values, value), f"{name} {argv}: accepted {value!r}"
    else:
        assert not str(value).startswith("/proc/"), f"{name} {argv}: accepted {value}"
        assert "a-file/below" not in str(value), f"{name} {argv}: accepted {value}"
    return "parsed"


def _parse_number(text: str) -> float | None:
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return None


def _value_of(cfg: object, option: str) -> object:
    for opt, value, *_ in declared_options(cfg):
        if opt == option:
            return value
    raise AssertionError(f"{option} not found")


OUTCOMES: dict[str, int] = {}


def _record(outcome: str) -> None:
    OUTCOMES[outcome] = OUTCOMES.get(outcome, 0) + 1


def test_the_table_covers_every_command():
    covered = {name for name, *_ in TABLE}
    assert covered == set(COMMANDS), set(COMMANDS) - covered
    assert len(TABLE) > 300


FAST = settings(
    max_examples=400,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@FAST
@given(cases())
def test_every_value_is_parsed_and_accepted_or_refused_in_one_line(case):
    _record(_run(case))


@pytest.mark.slow
@settings(max_examples=5000, deadline=None, suppress_health_check=list(HealthCheck))
@given(cases())
def test_every_value_is_parsed_and_accepted_or_refused_in_one_line_many(case):
    _record(_run(case))


@pytest.mark.slow
def test_each_command_refuses_an_out_of_range_value_of_each_kind_of_option():
    """Deterministic: for every command and numeric option, one value below its range."""
    for name, option, check, arity in TABLE:
        if not isinstance(check, Range):
            continue
        low = check.ge if check.ge is not None else check.gt
        if low is None:
            bad = "nan"
        else:
            bad = (
                repr(float(low) - 1.0)
                if check.gt is not None or low != int(low)
                else str(int(low) - 1)
            )
        outcome = _run((name, option, check, [bad] * arity))
        assert outcome in ("refused", "tyro"), (name, option, bad)
