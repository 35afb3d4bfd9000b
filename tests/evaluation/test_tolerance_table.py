"""`evaluate generalization`'s success-vs-tolerance table (results.json's
`success_vs_tolerance` and the printed table), from hand-made rows."""

from __future__ import annotations

import json

import pytest

from deformernet.evaluation.generalization import (
    CURVE_TOLERANCES,
    format_tolerance_table,
    summarize,
    tolerance_table,
    write_results,
)


def _row(initial, final, steps=3, seconds=1.0, inside=True, **kw):
    return {
        "object_type": "box_5kpa", "shape": "box", "stiffness_kpa": 5, "inside": inside,
        "initial_chamfer_paper": initial, "final_chamfer_paper": final,
        "initial_chamfer_mm": initial * 30, "final_chamfer_mm": final * 30,
        "steps": steps, "seconds": seconds, "mp_method": "oracle", **kw,
    }  # fmt: skip


ROWS = [
    _row(0.50, 0.04, steps=6, seconds=3.0, fine_steps=2),  # a success everywhere
    _row(0.40, 0.08, steps=5, seconds=2.0, fine_steps=1),  # from 0.1 up
    _row(0.30, 0.12, steps=4, seconds=1.0, fine_steps=0),  # from 0.15 up
    _row(0.12, 0.11, steps=1, seconds=0.5, fine_steps=0),  # starts below 0.15 and above
    _row(0.60, 0.35, steps=2, seconds=4.0, fine_steps=0, inside=False),  # only at 0.4
]


def test_the_table_has_the_papers_tolerances_and_medians_per_episode():
    table = tolerance_table(ROWS, 0.1)
    assert table["tolerances"] == list(CURVE_TOLERANCES) == [0.05, 0.1, 0.15, 0.2, 0.3, 0.4]
    inside = table["groups"]["box_5kpa/inside"]
    got = {
        t: (v["successes"], v["evaluated"], v["start_below"]) for t, v in inside["success"].items()
    }
    assert got == {
        "0.05": (1, 4, 0), "0.1": (2, 4, 0), "0.15": (3, 3, 1), "0.2": (3, 3, 1),
        "0.3": (3, 3, 1), "0.4": (2, 2, 2),
    }  # fmt: skip
    assert [inside["success"][t]["loop_ran_to_it"] for t in ("0.05", "0.1", "0.4")] == [
        False, True, True,
    ]  # fmt: skip
    assert inside["median_steps"] == 4.5 and inside["median_seconds"] == 1.5
    assert inside["median_fine_steps"] == 0.5
    assert inside["median_final_chamfer_mm"] == pytest.approx(0.095 * 30)
    everything = table["all"]
    assert everything["episodes"] == 5 and everything["success"]["0.4"]["successes"] == 3
    assert everything["median_steps"] == 4 and everything["median_seconds"] == 2.0


def test_rows_written_before_the_fine_phase_have_no_fine_median():
    rows = [{k: v for k, v in r.items() if k != "fine_steps"} for r in ROWS]
    assert tolerance_table(rows, 0.2)["all"]["median_fine_steps"] is None
    assert "    -" in format_tolerance_table(tolerance_table(rows, 0.2))


def test_the_table_is_printed_and_written_beside_the_existing_keys(tmp_path):
    text = format_tolerance_table(tolerance_table(ROWS, 0.1))
    head, inside, outside, everything, note = text.splitlines()
    assert all(f"@{t:g}" in head for t in CURVE_TOLERANCES)
    assert inside.startswith("box_5kpa/inside") and "1/4  25%*" in inside and "3/3 100% " in inside
    assert outside.startswith("box_5kpa/outside") and everything.startswith("all ")
    assert "4.5" in inside and "1.5" in inside
    assert "below the loop's tolerance 0.1" in note
    results = {
        "episodes": ROWS, "summary": summarize(ROWS, 0.1), "tolerances": [0.1, 0.15, 0.2],
        "loop_tolerance_chamfer_paper": 0.1, "tolerance_note": "",
    }  # fmt: skip
    write_results(tmp_path, results)
    data = json.loads((tmp_path / "results.json").read_text())
    assert set(results) <= set(data)
    assert data["summary"]["box_5kpa/inside"]["success"]["0.1"]["successes"] == 2
    assert (
        data["success_vs_tolerance"]
        == tolerance_table(ROWS, 0.1)
        == results["success_vs_tolerance"]
    )
    assert "fine_steps" in (tmp_path / "results.csv").read_text().splitlines()[0].split(",")
