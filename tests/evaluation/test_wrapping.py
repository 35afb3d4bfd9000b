"""`deformernet evaluate wrapping` at a tiny size: random vessel placements, the wrap from the
cloud, coverage per placement, the video, the Rerun recording and the results."""

import json

import numpy as np
import pytest

from deformernet.evaluation.wrapping import EvaluateWrappingConfig, evaluate_wrapping
from deformernet.sim import wrapping_scene as ws
from deformernet.sim.world import SimWorld


def test_a_placed_vessel_is_where_the_world_says_and_collides_there():
    w = SimWorld(ws.wrapping_world_config(arms=1, settle_time=0.3))
    try:
        w.reset(ws.sheet_params(), seed=0)
        v = ws.sample_vessel(np.random.default_rng(4))
        ws.place_vessel(w, v)
        got = ws.world_vessel(w)
        np.testing.assert_allclose(got.center, v.center, atol=1e-9)
        np.testing.assert_allclose(np.abs(got.axis), np.abs(v.axis), atol=1e-9)
        assert got.radius == pytest.approx(v.radius) and got.length == pytest.approx(v.length)
        lo, hi = ws.VESSEL_RADIUS_RANGE
        assert lo <= v.radius <= hi and abs(v.center[1]) <= ws.VESSEL_SHIFT[1]
        # lifting the sheet's middle straight up meets the vessel where it now is
        below = np.array([v.center[0], v.center[1], 0.003])
        w.grasp(below)
        w.move_tool_to(below + [0, 0, 0.03])
        assert ws.vessel_contacts(w) > 0
    finally:
        w.close()


def test_evaluate_wrapping_tiny_writes_results_a_plot_and_a_video(tmp_path):
    pytest.importorskip("rerun")
    from deformernet.evaluation.view import read_recording

    cfg = EvaluateWrappingConfig(placements=2, seed=5, out=tmp_path / "w", progress=False)
    cfg.video = tmp_path / "w" / "wrap.gif"
    cfg.view, cfg.view_out = "rerun", tmp_path / "w" / "wrap.rrd"
    res = evaluate_wrapping(cfg)
    got = read_recording(cfg.view_out)
    n = len(cfg.wrap.fractions) + 1  # the flat sheet, then every waypoint, per placement
    assert len(got["/coverage_percent"]["scalars"]) == 2 * n
    assert set(got["/world/tool"]["sizes"]) == {2}  # both tools at every step
    assert res["placements"] == 2
    for e in res["episodes"]:
        trace = e["coverage_trace"]
        assert trace[0] < 0.05 and e["final_coverage"] > 0.8  # bare, then wrapped
        assert e["goal_coverage"] >= ws.COVERAGE_SUCCESS  # only wrappable placements
        assert e["success"] == (e["final_coverage"] >= ws.COVERAGE_SUCCESS)
        assert e["grasp_error_mm"] < 1.0 and e["blocked_moves"] == 0
    saved = json.loads((tmp_path / "w" / "results.json").read_text())
    assert saved["successes"] == res["successes"] and "metric_notes" in saved
    assert (tmp_path / "w" / "coverage.png").stat().st_size > 1000
    assert (tmp_path / "w" / "wrap.gif").stat().st_size > 1000


def test_a_one_arm_world_and_a_bad_video_name_are_refused_in_one_line(tmp_path):
    cfg = EvaluateWrappingConfig(out=tmp_path / "w")
    cfg.world.arms = 1
    with pytest.raises(ValueError, match="--world.arms: wrapping uses two arms"):
        evaluate_wrapping(cfg)
    cfg = EvaluateWrappingConfig(out=tmp_path / "w", video=tmp_path / "w.avi")
    with pytest.raises(ValueError, match="--video: .*w.avi must end in .gif or .mp4"):
        evaluate_wrapping(cfg)
