"""`evaluate generalization --error-sources`: the cause of each miss and the model's error."""

from __future__ import annotations

import numpy as np
import pytest

from deformernet.control.config import Regrasp
from deformernet.evaluation.error_sources import miss_cause, summarize_error_sources
from deformernet.evaluation.generalization import GeneralizationConfig, run_generalization
from tests.evaluation._helpers import tiny_generalization_config


@pytest.mark.parametrize(
    ("values", "stop", "cause"),
    [
        ((0.05, 0.0, 0.02, 0.03), "success", None),
        ((0.3, 0.2, 0.02, 0.03), "no_progress_chamfer", "sensing"),
        ((0.3, 0.0, 0.15, 0.03), "no_progress_chamfer", "unreachable"),
        ((0.3, 0.0, 0.02, 0.03), "no_progress_small_action", "stop_rule"),
        ((0.3, 0.0, 0.02, 0.03), "step_limit", "model"),
        ((0.3, 0.0, 0.02, 0.4), "no_progress_chamfer", "path"),
    ],
)
def test_each_miss_is_put_down_to_the_first_cause_that_explains_it(values, stop, cause):
    assert miss_cause(*values, stop, 0.1) == cause


def _still(current, goal):
    """A controller that never moves: the loop stops on the small-action rule at once."""
    return np.zeros(3)


def test_a_controller_that_never_moves_loses_every_goal_to_the_stop_rule(tmp_path):
    cfg = tiny_generalization_config(
        tmp_path / "ev", 3, goals_per_object=2, regrasp=Regrasp(regrasps=0), error_sources=True
    )
    res = run_generalization(cfg, policies={"box": _still})
    for e in res["episodes"]:
        assert e["stop_reason"] == "no_progress_small_action"
        ((to_go, err),) = e["model_error_steps"]  # one observation: the start
        assert to_go > 3.0 and err == pytest.approx(to_go)  # the error is the whole move
        # the goal was made by one tool move from this start, so one move reproduces it
        assert e["reach_chamfer_paper"] < 0.5 * e["initial_chamfer_paper"]
        # nothing moved: the move left is the straight move from the same start
        assert e["move_left_chamfer_paper"] == pytest.approx(e["reach_chamfer_paper"], abs=0.02)
        assert e["final_chamfer_paper"] == e["initial_chamfer_paper"]
        expected = "stop_rule" if e["reach_chamfer_paper"] < 0.2 else "unreachable"
        assert e["miss_cause"] == (expected if e["final_chamfer_paper"] >= 0.2 else None)
    table = res["error_sources"]
    assert table["episodes"] == 2
    assert table["miss_causes"]["stop_rule"] >= 1
    assert sum(table["miss_causes"].values()) == table["misses"]
    assert sum(b["observations"] for b in table["model_error_by_distance"]) == 2


def test_error_sources_need_the_goals_own_grasp(tmp_path):
    cfg = GeneralizationConfig(out=tmp_path / "ev", error_sources=True, progress=False)
    with pytest.raises(ValueError, match="--error-sources: needs --mp-method oracle"):
        run_generalization(cfg, policies={"box": _still})


def test_the_summary_bins_the_model_error_by_distance_to_go():
    common = {"sensing_floor_chamfer_paper": 0.0}
    rows = [
        {**common, "miss_cause": None, "model_error_steps": [[2.0, 1.0], [20.0, 8.0]],
         "stop_reason": "success", "reach_chamfer_paper": 0.01, "final_to_go_mm": 2.0},
        {**common, "miss_cause": "model", "model_error_steps": [[30.0, 12.0]],
         "stop_reason": "step_limit", "reach_chamfer_paper": 0.3, "final_to_go_mm": 30.0},
    ]  # fmt: skip
    s = summarize_error_sources(rows, 0.2)
    bins = {tuple(b["to_go_mm"]): b for b in s["model_error_by_distance"]}
    assert bins[(0.0, 3.0)]["median_error_mm"] == 1.0
    assert bins[(12.0, 25.0)]["median_error_mm"] == 8.0
    assert bins[(25.0, None)]["median_relative_error"] == pytest.approx(0.4)
    assert s["misses"] == 1 and s["miss_causes"]["model"] == 1 and s["unreachable_goals"] == 1
