"""The shared evaluation runner: rows stored as they finish, resumption, refusal of another
evaluation's folder, the results file's layout, and what it closes."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest

from deformernet.control.servo import ServoConfig, ShapeServo
from deformernet.evaluation.robustness import RobustnessConfig, run_robustness
from deformernet.evaluation.runner import MARK, EvaluationRun, write_results_json
from deformernet.sim.objects import ObjectChoice


@dataclass
class _Cfg:
    seed: int = 0
    progress: bool = False
    out: Path = Path("x")


def _run(out: Path, plan, **kw) -> EvaluationRun:
    return EvaluationRun("evaluate test", _Cfg(seed=kw.pop("seed", 0), out=out), out, plan, **kw)


def _square_all(out: Path, plan, stop_after: int | None = None) -> tuple[list[dict], list[str]]:
    """Run every planned key (row: its square), raising after `stop_after` new rows."""
    ran = []
    with _run(out, plan) as run:
        for k in plan:
            if run.done(k):
                continue
            if stop_after is not None and len(ran) == stop_after:
                raise KeyboardInterrupt
            ran.append(k)
            run.add(k, {"key": k, "value": int(k) ** 2})
    return run.rows, ran


def test_an_interrupted_run_resumes_with_only_the_missing_episodes(tmp_path):
    plan = [str(i) for i in (3, 1, 2, 0)]
    with pytest.raises(KeyboardInterrupt):
        _square_all(tmp_path / "ev", plan, stop_after=2)
    stored = sorted(p.name for p in (tmp_path / "ev" / "episodes").glob("*.json"))
    assert stored == ["1.json", "3.json", MARK]
    rows, ran = _square_all(tmp_path / "ev", plan)
    assert ran == ["2", "0"]
    assert [r["key"] for r in rows] == plan  # plan order, whatever order they finished in
    whole, _ = _square_all(tmp_path / "whole", plan)
    assert rows == whole
    assert json.loads((tmp_path / "ev" / "resolved_config.json").read_text())["type"] == "_Cfg"


def test_a_folder_with_another_evaluations_episodes_is_refused(tmp_path):
    _square_all(tmp_path / "ev", ["0"])
    with pytest.raises(ValueError, match=r"--out .*another evaluation \(it differs in seed\)"):
        _run(tmp_path / "ev", ["0"], seed=5)
    _run(tmp_path / "ev", ["0"], progress=True).close()  # progress may change between runs


def test_a_repeated_key_and_an_unwritable_out_are_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="repeats keys"):
        _run(tmp_path / "ev", ["a", "b", "a"])
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=r"--out: .*file.* is a file"):
        _run(tmp_path / "file", ["a"])
    assert not (tmp_path / "ev").exists()


def test_results_put_the_command_first_and_the_episodes_and_time_last(tmp_path):
    with _run(tmp_path / "ev", ["0", "1"]) as run:
        run.add("1", {"v": (1, 2)})
        res = run.results({"summary": {"n": 1}})
    assert list(res) == ["command", "summary", "episodes", "wall_seconds"]
    assert res["episodes"] == [{"v": [1, 2]}]  # as stored: JSON types
    write_results_json(tmp_path / "ev", {**res, "t": (0.5,)})
    assert json.loads((tmp_path / "ev" / "results.json").read_text())["t"] == [0.5]


def test_what_the_run_was_given_to_close_is_closed_last_first_on_an_error(tmp_path):
    closed = []

    class Thing:
        def __init__(self, name: str) -> None:
            self.name = name

        def close(self) -> None:
            closed.append(self.name)

    with pytest.raises(RuntimeError), _run(tmp_path / "ev", ["0"]) as run:
        run.closing(Thing("world"))
        run.closing(Thing("viewer"))
        raise RuntimeError("episode failed")
    assert closed == ["viewer", "world"]


def test_an_interrupted_robustness_sweep_resumes_to_the_uninterrupted_results(
    tmp_path, monkeypatch
):
    def cfg(out: Path) -> RobustnessConfig:
        c = RobustnessConfig(
            oracle=True,
            out=out,
            episodes=2,
            sigmas_mm=(0.0, 2.0),
            goal_modes=("clean",),
            object=ObjectChoice(target_vertices=150),
            servo=ServoConfig(max_steps=3),
            seed=4,
            progress=False,
        )
        c.world.settle_time = 0.3
        return c

    whole = run_robustness(cfg(tmp_path / "whole"))
    real, calls = ShapeServo.run, {"n": 0, "die_at": 3}

    def counted(self, goal, *a, **k):
        calls["n"] += 1
        if calls["n"] == calls["die_at"]:
            raise KeyboardInterrupt
        return real(self, goal, *a, **k)

    monkeypatch.setattr(ShapeServo, "run", counted)
    with pytest.raises(KeyboardInterrupt):
        run_robustness(cfg(tmp_path / "cut"))
    calls.update(n=0, die_at=-1)
    resumed = run_robustness(cfg(tmp_path / "cut"))
    assert calls["n"] == 2  # the two episodes the interruption left undone

    def same(res: dict) -> list[dict]:
        drop = ("seconds", "timings_s")
        return [{k: v for k, v in e.items() if k not in drop} for e in res["episodes"]]

    assert same(resumed) == same(whole)
    assert [lv["success_rate"] for lv in resumed["levels"]] == [
        lv["success_rate"] for lv in whole["levels"]
    ]
