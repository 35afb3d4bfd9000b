"""`evaluate generalization --arms 2` and `--goal-turn-deg`: tiny runs with untrained tiny
models write the table, the method that chose each grasp and the one-arm model beside, and
resume; the refusals come before any work, in one line."""

from __future__ import annotations

import json

import pytest
import torch

import deformernet.evaluation.generalization as gen
from deformernet.commands.evaluate_generalization import main
from deformernet.models.config import DeformerNetConfig, EncoderConfig
from deformernet.models.deformernet import DeformerNet

TINY = EncoderConfig(num_points=64, npoints=(32, 8), nsamples=(8, 8), mlps=((16,), (32,), (64,)))
SIZE = [
    "--objects-inside", "1", "--objects-outside", "0", "--goals-per-object", "1",
    "--target-vertices", "200", "--servo.max-steps", "2", "--no-progress",
]  # fmt: skip


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    torch.set_num_threads(1)
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT in the cwd


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Untrained tiny models of the three heads: one-arm translation, two-arm, rotation."""
    root = tmp_path_factory.mktemp("models")
    out = {}
    for name, head in (("one", {}), ("two", {"arms": 2}), ("rot", {"rotation": True})):
        torch.manual_seed(0)
        model = DeformerNet(DeformerNetConfig(encoder=TINY, head=(16,), **head))
        out[name] = model.save_pretrained(root / name, {"labels": {"scale_from_metres": 1000.0}})
    return out


def _results(out) -> dict:
    return json.loads((out / "results.json").read_text())


def _no_time(res: dict) -> dict:
    drop = {"seconds", "timings_s", "mean_seconds", "median_seconds", "wall_seconds"}

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items() if k not in drop}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    return clean({k: v for k, v in res.items() if k != "command"})


def _resumes_without_servoing(argv: list[str], out, monkeypatch) -> None:
    """The same command again: every episode is finished, nothing is servoed, same results."""
    before = _results(out)
    monkeypatch.setattr(gen, "_run_episode", lambda *a, **k: pytest.fail("servoed again"))
    main(argv)
    assert _no_time(_results(out)) == _no_time(before)


def test_a_two_arm_run_reports_the_pair_method_and_the_one_arm_model_and_resumes(
    tmp_path, models, monkeypatch
):
    out = tmp_path / "two"
    argv = [
        "--arms", "2", "--checkpoint", str(models["two"]), "--compare-one-arm",
        str(models["one"]), "--regrasps", "1", "--servo.min-action", "0", "--out", str(out),
        *SIZE,
    ]  # fmt: skip
    main(argv)
    res = _results(out)
    assert res["arms"] == 2 and res["mode"] == "two-arm"
    assert res["pair_methods"] == ["pair-alternate"]
    assert res["manipulation_point"].startswith("pair-alternate")
    (row,) = res["episodes"]
    assert row["pair_method"] == row["mp_method"] == "pair-alternate"  # default: never the oracle
    assert row["arms"] == 2 and len(row["grasp_pair"]) == 2 and row["separation_mm"] >= 50
    assert row["grasp_attempts"] == len(row["attempts"]) >= 2  # an untrained model misses
    assert all(a["pair_method"] == "pair-alternate" for a in row["attempts"])
    group = res["summary"]["box_5kpa/inside"]
    assert list(group["success"]) == ["0.1", "0.15", "0.2"] and group["mp_methods"] == [
        "pair-alternate"
    ]
    assert group["mean_steps"] == row["steps"] > 0 and group["mean_seconds"] > 0
    table = res["success_vs_tolerance"]
    assert table["tolerances"] == [0.05, 0.1, 0.15, 0.2, 0.3, 0.4]
    assert table["all"]["median_final_chamfer_mm"] == pytest.approx(row["final_chamfer_mm"])
    assert row["one_arm_steps"] >= 1 and isinstance(row["one_arm_success"], bool)
    beside = res["compare_one_arm"]
    assert beside["checkpoint"] == str(models["one"])
    assert beside["inside"]["0.2"]["evaluated"] == 1 and "one_arm" in beside["inside"]["0.2"]
    assert "pair_method" in (out / "results.csv").read_text().splitlines()[0]
    _resumes_without_servoing(argv, out, monkeypatch)


def test_a_turned_goal_run_with_a_rotation_head_reports_the_turn_and_resumes(
    tmp_path, models, monkeypatch
):
    out = tmp_path / "rot"
    argv = [
        "--goal-turn-deg", "30", "--checkpoint", str(models["rot"]), "--compare-one-arm",
        str(models["one"]), "--mp-method", "oracle", "--out", str(out), *SIZE,
    ]  # fmt: skip
    main(argv)
    res = _results(out)
    assert res["mode"] == "rotation" and res["goal_turn_deg"] == 30 and "pair_methods" not in res
    (row,) = res["episodes"]
    assert row["mp_method"] == "oracle" and "pair_method" not in row
    assert 0 < row["goal_turn_deg"] <= 30
    assert row["final_rotation_error_deg"] >= 0 and row["one_arm_final_rotation_error_deg"] >= 0
    rot = res["rotation"]["box_5kpa/inside"]
    assert rot["median_goal_turn_deg"] == pytest.approx(row["goal_turn_deg"])
    assert list(res["summary"]["box_5kpa/inside"]["success"]) == ["0.1", "0.15", "0.2"]
    assert res["compare_one_arm"]["inside"]["0.1"]["evaluated"] == 1
    config = json.loads((out / "episodes" / "evaluation.json").read_text())
    assert config["goal_turn_deg"] == 30
    _resumes_without_servoing(argv, out, monkeypatch)


def test_two_arm_turned_goals_put_a_one_arm_rotation_model_beside_the_translation_one(
    tmp_path, models
):
    """--arms 2 --goal-turn-deg: both one-arm models servo the same goal from the same first
    grasp; the rotation model turns arm 0's tool, the translation model does not."""
    out = tmp_path / "two_rot"
    argv = [
        "--arms", "2", "--goal-turn-deg", "30", "--checkpoint", str(models["two"]),
        "--compare-one-arm", str(models["one"]), "--compare-one-arm-rotation",
        str(models["rot"]), "--servo.min-action", "0", "--out", str(out), *SIZE,
    ]  # fmt: skip
    main(argv)
    res = _results(out)
    (row,) = res["episodes"]
    for prefix in ("one_arm_", "one_arm_rotation_"):
        assert row[f"{prefix}steps"] >= 1 and isinstance(row[f"{prefix}success"], bool)
        assert len(row[f"{prefix}final_rotation_error_deg"]) == 2  # per arm
    assert res["compare_one_arm_rotation"]["checkpoint"] == str(models["rot"])
    assert "one_arm_rotation" in res["compare_one_arm_rotation"]["inside"]["0.2"]
    rot = res["rotation"]["box_5kpa/inside"]
    assert rot["median_one_arm_rotation_final_rotation_error_deg"] is not None
    assert "one_arm_rotation_success" in (out / "results.csv").read_text().splitlines()[0]


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--goal-turn-deg", "20"], r"--goal-turn-deg 20: needs --checkpoint RUN of a one-arm "
         r"rotation head.*--rotation-max-deg A.*train --model.rotation"),
        (["--arms", "2", "--checkpoint", "{one}"], r"one: a one-arm translation head.* needs a "
         r"two-arm head.*train --model.arms 2"),
        (["--goal-turn-deg", "20", "--checkpoint", "{two}"], r"two: a two-arm head .*needs a "
         r"one-arm rotation head .*evaluate it with --arms 2"),
        (["--checkpoint", "{rot}"], r"rot: a one-arm rotation head .*evaluate it with "
         r"--goal-turn-deg"),
        (["--arms", "2", "--checkpoint", "{two}", "--compare-one-arm", "{two}"],
         r"two: a two-arm head .*needs a one-arm translation head"),
        (["--compare-one-arm", "{one}"], r"--compare-one-arm: compares with --arms 2 or"),
        (["--arms", "2", "--checkpoint", "{two}", "--compare-one-arm-rotation", "{rot}"],
         r"--compare-one-arm-rotation: compares on two-arm goals that turn the tools only"),
        (["--arms", "2", "--goal-turn-deg", "20", "--checkpoint", "{two}",
          "--compare-one-arm-rotation", "{one}"],
         r"one: a one-arm translation head.* needs a one-arm rotation head"),
        (["--arms", "2", "--checkpoint", "{two}", "--mp-method", "predictor"],
         r"--mp-method predictor: chooses one point; with --arms 2 the pair is chosen by "
         r"--pair-method"),
        (["--pair-method", "pair-predictor"], r"--pair-method pair-predictor: chooses two points"),
        (["--pair-order", "as-chosen"], r"--pair-order as-chosen: orders two points"),
        (["--world.arms", "2"], r"--world.arms: the evaluation sets it; give --arms 2"),
        (["--arms", "2", "--mp-method", "oracle", "--error-sources"],
         r"--error-sources: one-arm goals without a turn only"),
        (["--goal-turn-deg", "20", "--world.scene.sim.grasp-min-vertices", "4"],
         r"--goal-turn-deg: turning the tool needs at least 6 held vertices"),
        (["--arms", "3"], r"--arms"),
        (["--goal-turn-deg", "200"], r"--goal-turn-deg"),
    ],
)  # fmt: skip
def test_the_new_modes_refuse_bad_options_and_missing_or_wrong_models_before_any_work(
    tmp_path, models, argv, says
):
    out = tmp_path / "bad"
    argv = [a.format(**{k: str(v) for k, v in models.items()}) for a in argv]
    with pytest.raises(ValueError, match=says) as err:
        main([*argv, "--out", str(out), *SIZE])
    assert "\n" not in str(err.value)
    assert not out.exists()


def test_a_one_arm_run_records_none_of_the_new_modes(tmp_path):
    from tests.evaluation._helpers import tiny_generalization_config

    cfg = tiny_generalization_config(tmp_path / "one", 1)
    res = gen.run_generalization(cfg, policies={"box": lambda current, goal: [0.0, 0.0, 0.01]})
    new = {"arms", "goal_turn_deg", "mode", "pair_methods", "rotation", "compare_one_arm"}
    assert not new & set(res) and not new & set(res["episodes"][0])
    assert not {"pair_method", "one_arm_final_chamfer_paper"} & set(res["episodes"][0])
    mark = json.loads((tmp_path / "one" / "episodes" / "evaluation.json").read_text())
    assert not {"arms", "goal_turn_deg", "compare_one_arm"} & set(mark)
    assert list(res)[-3:] == ["episodes", "wall_seconds", "success_vs_tolerance"]


def test_two_arm_goals_are_servoed_by_the_shipped_two_arm_generalist_by_default(tmp_path):
    """`--arms 2` without --checkpoint resolves to the shipped two-arm model, which loads as a
    two-arm policy; a turned-goal run still needs its own --checkpoint."""
    from deformernet.models.policy import DeformerNetTwoArmPolicy
    from deformernet.models.zoo import TWO_ARM_GENERALIST, asset_path

    types = [("box", 5), ("hemisphere", 1)]
    cfg = gen.GeneralizationConfig(out=tmp_path / "two", arms=2)
    paths = gen._checkpoints(cfg, types, "two-arm")
    shipped = asset_path("models", TWO_ARM_GENERALIST)
    assert set(paths.values()) == {shipped}
    assert isinstance(gen._load_policy(shipped, "two-arm"), DeformerNetTwoArmPolicy)
    turned = gen.GeneralizationConfig(out=tmp_path / "turn", goal_turn_deg=20.0)
    with pytest.raises(ValueError, match="--goal-turn-deg 20: needs --checkpoint RUN"):
        gen._checkpoints(turned, types, "rotation")
