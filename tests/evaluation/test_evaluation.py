import json

import numpy as np

from deformernet.control.config import GraspChoice, Regrasp
from deformernet.evaluation.generalization import GeneralizationConfig, run_generalization
from tests.evaluation._helpers import tiny_generalization_config


def test_generalization_protocol_with_a_scripted_policy(tmp_path, monkeypatch):
    import deformernet.evaluation.generalization as gen

    goals = []
    real = gen.goal_episodes

    def recording(*args, **kwargs):
        for ep in real(*args, **kwargs):
            goals.append(ep.goal_tool_position)
            yield ep

    monkeypatch.setattr(gen, "goal_episodes", recording)
    robots = []
    real_robot = gen.SimRobot

    def robot_factory(world):
        r = real_robot(world)
        robots.append(r)
        return r

    monkeypatch.setattr(gen, "SimRobot", robot_factory)

    def oracle(current, goal):
        return np.clip(goals[-1] - robots[-1].tool_position(), -0.04, 0.04)

    cfg = tiny_generalization_config(tmp_path / "ev", 6, objects_outside=1)
    res = run_generalization(cfg, policies={"box": oracle})
    data = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert len(data["episodes"]) == 2 == len(res["episodes"])
    for e in data["episodes"]:
        for k in (
            "object_type",
            "inside",
            "initial_chamfer_paper",
            "final_chamfer_paper",
            "initial_chamfer_mm",
            "final_chamfer_mm",
            "steps",
            "seconds",
            "stop_reason",
        ):
            assert k in e
        assert e["final_chamfer_mm"] < e["initial_chamfer_mm"]
    assert {e["inside"] for e in data["episodes"]} == {True, False}
    for f in ("results.csv", "final_chamfer_boxplot.png", "success_vs_tolerance.png"):
        assert (tmp_path / "ev" / f).stat().st_size > 0
    assert "oracle" in data["manipulation_point"]


def test_missing_model_is_a_clear_error(tmp_path):
    import pytest

    cfg = GeneralizationConfig(out=tmp_path, shape=("box",), checkpoint=(tmp_path / "nope",))
    with pytest.raises(FileNotFoundError, match="nope: no such checkpoint"):
        run_generalization(cfg)


def test_several_object_types_each_get_their_own_model(tmp_path):
    import pytest

    from deformernet.evaluation.generalization import _checkpoints
    from deformernet.models.zoo import resolve_checkpoint

    calls = []

    def policy_for(name):
        def policy(current, goal):
            calls.append(name)
            return np.zeros(3)

        return policy

    cfg = tiny_generalization_config(
        tmp_path / "ev", 1, shape=("box", "cylinder"), stiffness=(1, 10)
    )
    names = ["box_1kpa", "box_10kpa", "cylinder_1kpa", "cylinder_10kpa"]
    res = run_generalization(cfg, policies={n: policy_for(n) for n in names})
    assert [e["object_type"] for e in res["episodes"]] == names
    assert [e["stiffness_kpa"] for e in res["episodes"]] == [1, 10, 1, 10]
    assert set(calls) == set(names)
    assert set(res["summary"]) == {f"{n}/inside" for n in names}
    # --models-dir: a run folder per type (its best/ is used), shipped models for the rest.
    run = tmp_path / "models" / "box_1kpa" / "best"
    run.mkdir(parents=True)
    paths = _checkpoints(
        GeneralizationConfig(shape=("box",), stiffness=(1, 5), models_dir=tmp_path / "models"),
        [("box", 1), ("box", 5)],
    )
    assert paths == {"box_1kpa": run, "box_5kpa": resolve_checkpoint(None, "box", 5)}
    one = _checkpoints(
        GeneralizationConfig(stiffness=(1, 5), checkpoint=(run,)), [("box", 1), ("box", 5)]
    )
    assert one == {"box_1kpa": run, "box_5kpa": run}  # one checkpoint serves every type
    with pytest.raises(ValueError, match="one per object type"):
        _checkpoints(
            GeneralizationConfig(stiffness=(1, 5, 10), checkpoint=(run, run)),
            [("box", 1), ("box", 5), ("box", 10)],
        )
    with pytest.raises(ValueError, match="stiffness"):
        run_generalization(GeneralizationConfig(out=tmp_path / "x", stiffness=(7,)))


def _row(initial: float, final: float, inside: bool = True, **kw) -> dict:
    return {
        "object_type": "box_5kpa", "shape": "box", "object": "box", "inside": inside,
        "initial_chamfer_paper": initial, "final_chamfer_paper": final,
        "initial_chamfer_mm": initial * 50, "final_chamfer_mm": final * 50,
        "steps": 3, "seconds": 1.0, "mp_method": "oracle", **kw,
    }  # fmt: skip


def test_goals_starting_below_a_tolerance_are_counted_apart():
    from deformernet.evaluation.generalization import format_table, summarize

    rows = [
        _row(0.50, 0.08),  # a success at every tolerance
        _row(0.40, 0.12),  # below 0.15 and 0.2, not 0.1
        _row(0.30, 0.18),  # below 0.2 only
        _row(0.30, 0.25),  # no success
        _row(0.18, 0.05),  # starts below 0.2: left out there, counts at 0.1 and 0.15
        _row(0.09, 0.09),  # starts below every tolerance: never a success
        _row(0.60, 0.30, inside=False),
    ]
    s = summarize(rows, loop_tol=0.2, tolerances=(0.1, 0.15, 0.2))
    inside = s["box_5kpa/inside"]
    assert inside["episodes"] == 6 and inside["start_below_tol"] == 2
    got = {
        t: (v["successes"], v["evaluated"], v["start_below"]) for t, v in inside["success"].items()
    }
    assert got == {"0.1": (2, 5, 1), "0.15": (3, 5, 1), "0.2": (3, 4, 2)}
    assert inside["success"]["0.2"]["success_rate"] == 0.75 == inside["success_rate_loop_tolerance"]
    assert [inside["success"][t]["loop_ran_to_it"] for t in ("0.1", "0.15", "0.2")] == [
        False, False, True,
    ]  # fmt: skip
    assert inside["mp_methods"] == ["oracle"]
    assert s["box_5kpa/outside"]["success"]["0.2"] == {
        "success_rate": 0.0, "successes": 0, "evaluated": 1, "start_below": 0,
        "loop_ran_to_it": True,
    }  # fmt: skip
    only_below = summarize([_row(0.05, 0.04)], 0.2)["box_5kpa/inside"]
    assert only_below["success"]["0.2"]["success_rate"] is None  # nothing left to rate
    table = format_table(s, (0.1, 0.15, 0.2))
    line = next(x for x in table.splitlines() if x.startswith("box_5kpa/inside"))
    assert "1/1/2" in line and "2/5  40%*" in line and "3/5  60%*" in line and "3/4  75% " in line
    # Run to 0.1, every column is meaningful: no mark.
    s01 = summarize(rows, loop_tol=0.1, tolerances=(0.1, 0.15, 0.2))["box_5kpa/inside"]
    assert all(v["loop_ran_to_it"] for v in s01["success"].values())
    assert "*" not in format_table({"k": s01}, (0.1, 0.15, 0.2)).splitlines()[1]


def test_loop_to_0_1_rows_and_outputs(tmp_path):
    import tyro

    from deformernet.evaluation.generalization import write_results

    cfg = tyro.cli(
        GeneralizationConfig,
        args=["--out", str(tmp_path / "ev"), "--servo.success-chamfer-paper", "0.1",
              "--objects-inside", "1", "--objects-outside", "0", "--goals-per-object", "1",
              "--target-vertices", "150", "--mp-method", "oracle", "--servo.max-steps", "1",
              "--no-progress"],
    )  # fmt: skip
    assert cfg.servo.success_chamfer_paper == 0.1
    res = run_generalization(cfg, policies={"box": lambda c, g: np.zeros(3)})
    assert res["loop_tolerance_chamfer_paper"] == 0.1 and res["tolerances"] == [0.1, 0.15, 0.2]
    assert (
        "ran to chamfer_paper < 0.1" in res["tolerance_note"] and "*" not in res["tolerance_note"]
    )
    (e,) = res["episodes"]
    assert e["mp_method"] == "oracle" and e["start_below_tol"] == (e["initial_chamfer_paper"] < 0.1)
    csv_head = (tmp_path / "ev" / "results.csv").read_text().splitlines()[0].split(",")
    assert {"mp_method", "start_below_tol", "success"} <= set(csv_head)
    # A loop tolerance of 0.2 marks the rates below it, in results.json and the note.
    rows = [_row(0.5, 0.15), _row(0.1, 0.05), _row(0.3, 0.25, inside=False)]
    from deformernet.evaluation.generalization import summarize, tolerance_note

    out = tmp_path / "hand"
    out.mkdir()
    write_results(out, {
        "episodes": rows, "summary": summarize(rows, 0.2), "tolerances": [0.1, 0.15, 0.2],
        "loop_tolerance_chamfer_paper": 0.2,
        "tolerance_note": tolerance_note(0.2, (0.1, 0.15, 0.2)),
    })  # fmt: skip
    data = json.loads((out / "results.json").read_text())
    assert data["summary"]["box_5kpa/inside"]["success"]["0.1"]["loop_ran_to_it"] is False
    assert "* at 0.1, 0.15" in data["tolerance_note"]
    assert (out / "success_vs_tolerance.png").stat().st_size > 0
    import pytest

    for bad in (["--tolerances", "0.1", "0.1"], ["--tolerances", "-1"],
                ["--servo.success-chamfer-paper", "0"]):  # fmt: skip
        with pytest.raises(ValueError, match="tolerances|success_chamfer_paper"):
            run_generalization(
                tyro.cli(GeneralizationConfig, args=["--out", str(tmp_path / "b"), *bad])
            )


def test_evaluations_record_their_command(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(
        "sys.argv",
        ["deformernet evaluate generalization", "evaluate", "generalization", "--seed", "3"],
    )
    cfg = tiny_generalization_config(tmp_path / "ev", 1, grasp=GraspChoice())
    run_generalization(cfg, policies={"box": lambda c, g: np.zeros(3)})
    res = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert res["command"] == "deformernet evaluate generalization --seed 3"


def test_a_miss_is_re_grasped_at_the_next_best_point(tmp_path):
    """A policy that never moves misses every goal that starts above the tolerance: each such
    goal is grasped 1 + `regrasps` times, each point far from the others, from the rest shape
    (same start, same first result); `--regrasps 0` and the one-point methods grasp once."""
    import pytest

    from deformernet.evaluation.generalization import format_table

    def run(name: str, method: str, regrasps: int) -> dict:
        cfg = tiny_generalization_config(
            tmp_path / name,
            2,
            goals_per_object=2,
            grasp=GraspChoice(mp_method=method),
            regrasp=Regrasp(regrasps, 20.0),
        )
        return run_generalization(cfg, policies={"box": lambda c, g: np.zeros(3)})

    res = run("r2", "random", 2)
    once = run("r0", "random", 0)
    oracle = run("or", "oracle", 2)
    assert any(not e["start_below_tol"] for e in res["episodes"])  # something to re-grasp
    for e, e0, eo in zip(res["episodes"], once["episodes"], oracle["episodes"], strict=True):
        missed = not e["start_below_tol"]
        back = e["returned_to_best"]  # the last try ended farther than an earlier one
        assert e["grasp_attempts"] == (3 + back if missed else 1)
        assert e0["grasp_attempts"] == eo["grasp_attempts"] == 1
        pts = np.array(e["grasp_points"])
        assert len(pts) == e["grasp_attempts"] and np.allclose(pts[-1], e["grasp_point"])
        finals = e["attempt_final_chamfer_paper"]
        if back:  # the return grasps the best earlier point again
            best = int(np.argmin(finals[:-1]))
            assert finals[best] < finals[-2] and np.allclose(pts[-1], pts[best])
            pts = pts[:-1]
        gaps = [np.linalg.norm(p - q) for i, p in enumerate(pts) for q in pts[i + 1 :]]
        assert all(g >= 0.02 for g in gaps)
        # every attempt starts at rest (a grasp itself moves the shape a little)
        assert e["initial_chamfer_paper"] == pytest.approx(e0["initial_chamfer_paper"], abs=0.01)
        assert e["final_chamfer_paper"] == pytest.approx(e["initial_chamfer_paper"], abs=0.02)
        assert e["success"] is False and e["steps"] == 0
    # the first goal's first attempt is the one-grasp run's (the random draws diverge after)
    first, first0 = res["episodes"][0], once["episodes"][0]
    assert np.allclose(first["grasp_points"][0], first0["grasp_point"])
    assert first["first_final_chamfer_paper"] == pytest.approx(first0["final_chamfer_paper"])
    assert first["attempt_final_chamfer_paper"][0] == first["first_final_chamfer_paper"]
    assert first["attempt_final_chamfer_paper"][-1] == first["final_chamfer_paper"]
    assert len(first["attempt_final_chamfer_paper"]) == first["grasp_attempts"]
    assert res["regrasps"] == 2 and res["regrasp_radius_mm"] == 20.0
    s = res["summary"]["box_5kpa/inside"]
    assert s["regrasped"] == sum(not e["start_below_tol"] for e in res["episodes"])
    assert s["success_first_grasp"]["0.2"]["successes"] == 0
    assert "1st grasp" in format_table(res["summary"], res["tolerances"])
    refusals = (
        ({"regrasps": -1}, r"--regrasps: must be in \[0, 1000\], got -1"),
        ({"regrasps": 1.5}, "--regrasps: must be a whole number"),
        ({"regrasp_radius_mm": 0.0}, r"--regrasp-radius-mm: must be in \(0, 10000\]"),
        ({"regrasp_above": 0.5}, r"--regrasp-above: must be in \[1, 100\], got 0.5"),
        ({"regrasp_above": float("nan")}, "--regrasp-above: must be .*got nan"),
    )
    for bad, match in refusals:
        with pytest.raises(ValueError, match=match):
            run_generalization(GeneralizationConfig(out=tmp_path / "bad", regrasp=Regrasp(**bad)))


def test_the_summary_keeps_the_first_grasp_result_apart():
    from deformernet.evaluation.generalization import summarize

    rows = [
        _row(0.5, 0.1, grasp_attempts=2, first_final_chamfer_paper=0.3),  # saved by a re-grasp
        _row(0.5, 0.1, grasp_attempts=1, first_final_chamfer_paper=0.1),
        _row(0.5, 0.4, grasp_attempts=2, first_final_chamfer_paper=0.25),  # missed twice
        _row(0.5, 0.12),  # a row written before re-grasps: its final result is its first
    ]
    s = summarize(rows, loop_tol=0.2, tolerances=(0.1, 0.2))["box_5kpa/inside"]
    assert s["success"]["0.2"]["successes"] == 3 and s["regrasped"] == 2
    assert s["success_first_grasp"]["0.2"]["successes"] == 2
    assert s["success_first_grasp"]["0.1"]["successes"] == 0


def test_a_regrasp_follows_only_a_miss_above_the_bound_and_ends_at_the_best_grasp(monkeypatch):
    """`regrasp_above`: an attempt that ended between the tolerance and the bound is kept, one
    that ended at or above it is followed by a grasp elsewhere; a success always ends it.
    `return_to_best`: when the last attempt missed and an earlier one ended closer, the tool
    grasps that earlier point again and servoes once more."""
    from types import SimpleNamespace

    import deformernet.evaluation.episodes as episodes

    def elsewhere(world, ep, selector, tried, radius):  # the next point, no simulation
        ep.grasp_point = np.full(3, float(len(tried)))
        return True

    monkeypatch.setattr(episodes, "regrasp_elsewhere", elsewhere)
    monkeypatch.setattr(episodes, "grasp_from_rest", lambda world, ep, p: (np.asarray(p), {}))

    def attempts(finals: list[float], above: float, back: bool = True):
        it = iter(finals)
        ep = SimpleNamespace(grasp_point=np.zeros(3))

        def run():
            f = next(it)
            return SimpleNamespace(chamfer_paper=[0.5, f], success=f < 0.1)

        out = episodes.servo_with_regrasps(
            None, run, ep, SimpleNamespace(ranks=True),
            Regrasp(regrasps=3, regrasp_above=above, return_to_best=back), 0.1,
        )  # fmt: skip
        return [r.chamfer_paper[-1] for r in out.records], out

    assert attempts([0.15, 0.05], above=1.0)[0] == [0.15, 0.05]  # every miss re-grasps
    assert attempts([0.15, 0.05], above=2.0)[0] == [0.15]  # 0.15 < 2 x 0.1: kept
    assert attempts([0.25, 0.19, 0.05], above=2.0)[0] == [0.25, 0.19]  # 0.2 and up: re-grasp
    assert attempts([0.3] * 5, above=2.0)[0] == [0.3] * 4  # at most 3 re-grasps, none better
    assert attempts([0.05], above=2.0)[0] == [0.05]
    finals, out = attempts([0.3, 0.5, 0.4, 0.6, 0.31], above=1.0)
    assert finals == [0.3, 0.5, 0.4, 0.6, 0.31] and out.returned_to_best
    np.testing.assert_array_equal(out.tried[-1], out.tried[0])  # back at the first grasp
    finals, out = attempts([0.3, 0.5, 0.4, 0.6], above=1.0, back=False)
    assert finals == [0.3, 0.5, 0.4, 0.6] and not out.returned_to_best


class _ReachWorld:
    """A world whose PSM reaches only the given points (grasp raises ValueError elsewhere)."""

    def __init__(self, reachable: np.ndarray) -> None:
        self.reachable = np.asarray(reachable, dtype=np.float64)
        self.tries = 0

    def set_state(self, state) -> None:
        pass

    def get_state(self) -> dict:
        return {}

    def grasp(self, p) -> None:
        self.tries += 1
        if not np.isclose(self.reachable, p).all(axis=1).any():
            raise ValueError("outside the PSM workspace")


def test_a_grasp_falls_back_to_the_nearest_reachable_candidate_however_far_down_the_list():
    """The chosen point and its 19 nearest candidates lie outside the PSM workspace (a large
    object's far edge): the grasp is the 20th nearest, not an error; with nothing reachable,
    one RuntimeError."""
    import pytest

    from deformernet.evaluation.episodes import grasp_nearest

    cand = np.column_stack([np.linspace(0.0, 0.2, 21), np.zeros(21), np.zeros(21)])
    world = _ReachWorld(cand[20:])
    point, _ = grasp_nearest(world, {}, cand, cand[0])
    np.testing.assert_array_equal(point, cand[20])
    with pytest.raises(RuntimeError, match="no candidate near the selected point"):
        grasp_nearest(_ReachWorld(np.full((1, 3), 9.0)), {}, cand, cand[0])


def test_a_regrasp_keeps_away_from_the_tried_points_when_it_falls_back_and_ends_when_none_is_left():
    """When the PSM cannot reach the re-grasp's point, the candidate grasped in its place is
    also at least the radius from the tried points; with nothing reachable there, no re-grasp
    (False), not an error."""
    from types import SimpleNamespace

    from deformernet.control.manipulation_point import MPInputs, MPSelection
    from deformernet.evaluation.episodes import regrasp_elsewhere

    cand = np.column_stack([np.linspace(0.0, 0.2, 21), np.zeros(21), np.zeros(21)])
    cloud = np.zeros((8, 3))

    class Pick:  # answers candidate 3 (30 mm from the tried candidate 0), out of reach
        method, ranks = "predictor", True

        def select(self, inputs):
            return MPSelection(cand[3].copy(), 3, cand[3].copy(), self.method)

    def episode():
        return SimpleNamespace(
            rest_state={}, candidates=cand, mp_inputs=lambda: MPInputs(cloud, cloud, cand)
        )

    ep = episode()  # reachable: candidate 1 (10 mm from the tried one) and candidate 6
    assert regrasp_elsewhere(_ReachWorld(cand[[1, 6]]), ep, Pick(), [cand[0]], 0.025)
    np.testing.assert_array_equal(ep.grasp_point, cand[6])
    ep = episode()  # only candidate 1 reachable, inside the radius: no re-grasp
    assert not regrasp_elsewhere(_ReachWorld(cand[[1]]), ep, Pick(), [cand[0]], 0.025)
