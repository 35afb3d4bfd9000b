"""`deformernet train --model.rotation` on data with tool rotations: pose_loss, geodesic
validation, a checkpoint that loads as a 9-output pose head, and the two refusals."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from deformernet.commands.train import main as main_train
from deformernet.models.deformernet import DeformerNet
from deformernet.training.train import POSE_CSV_FIELDS, run_training
from tests.training._helpers import (
    SMALL,
    check_refused,
    metrics_rows,
    self_motion,
    short_cli_run,
    short_run,
    short_training,
    tiny_dataset,
)

POSE = dataclasses.replace(SMALL, rotation=True)


@pytest.fixture(scope="module")
def rot_data(tmp_path_factory) -> Path:
    """2 pairs x 2 targets of 150-vertex boxes, each target turning the tool up to 20 degrees."""
    return tiny_dataset(tmp_path_factory, "rot", rotation_max_deg=20.0)


def test_pose_head_trains_and_loads_back(rot_data: Path, tmp_path: Path) -> None:
    run, rows = short_training(rot_data, tmp_path / "run", POSE, POSE_CSV_FIELDS)
    for r in rows:
        angle = float(r["val_angle_deg"])
        assert 0.0 <= angle <= 180.0 and math.isfinite(float(r["val_mean_error_mm"]))
        assert float(r["val_pose_loss"]) > float(r["val_mse_mm2"])
        assert 0.0 < float(r["val_zero_angle_deg"]) <= 2 * 20.0 + 2  # the labels' mean angle
        assert 0.0 <= float(r["train_angle_deg"]) <= 180.0
    config = json.loads((run / "best" / "config.json").read_text())
    assert config["labels"]["quantity"] == "tool displacement and rotation"
    assert config["labels"]["loss"] == "pose_loss" and "val_angle_deg" in config["metrics"]
    assert config["data"]["rotation"]["max_deg"] == 20.0
    no_turn = config["data"]["rotation"]["angle_stats"]["val"]["mean"]
    assert float(rows[0]["val_zero_angle_deg"]) == pytest.approx(no_turn, abs=0.2)
    for folder in ("best", "last"):
        model = DeformerNet.from_pretrained(run / folder)
        assert model.cfg.rotation and model.cfg.arms == 1 and model.cfg.out_dim == 9
    motion = self_motion(model)
    assert motion.translation.shape == (1, 1, 3) and motion.rotation is not None
    assert motion.rotation.shape == (1, 1, 3, 3)
    # --resume continues the pose run (its head and columns) to a third epoch
    run_training(short_run(str(rot_data), run, POSE, epochs=3, resume=True))
    assert [r["epoch"] for r in metrics_rows(run)] == ["1", "2", "3"]


def test_cli_trains_a_pose_head(rot_data: Path, tmp_path: Path) -> None:
    run = main_train(short_cli_run(rot_data, tmp_path / "cli", "--model.rotation"))
    assert DeformerNet.from_pretrained(run).cfg.out_dim == 9


def test_head_and_data_must_match(rot_data: Path, tmp_path: Path) -> None:
    """A pose head on translation-only data, or a translation head on rotation data, is refused
    in one line before the run folder exists."""
    cases = [
        ("synthetic:8", POSE, r"--model.rotation: --data synthetic:8 holds no tool rotations"),
        (str(rot_data), SMALL, r"holds tool rotation labels .* --model.rotation"),
    ]
    check_refused(cases, tmp_path / "refused")


@pytest.mark.parametrize("weight", [0.0, 480.0])
def test_rotation_weight_sets_the_objective(rot_data: Path, tmp_path: Path, weight: float) -> None:
    """`--rotation-weight W`: val_pose_loss = val_mse_mm2 + W x the mean angle (rad), and the
    checkpoint's labels record W."""
    out = tmp_path / f"w{weight:g}"
    main_train([*short_cli_run(rot_data, out, "--model.rotation"), "--rotation-weight",
                f"{weight:g}"])  # fmt: skip
    (row,) = metrics_rows(out)
    want = float(row["val_mse_mm2"]) + weight * math.radians(float(row["val_angle_deg"]))
    assert float(row["val_pose_loss"]) == pytest.approx(want, rel=1e-6)
    config = json.loads((out / "best" / "config.json").read_text())
    assert config["labels"]["rotation_weight"] == weight


@pytest.mark.parametrize("weight", [-1.0, float("nan"), True])
def test_a_bad_rotation_weight_is_refused(weight: object) -> None:
    from deformernet.training.config import TrainConfig

    with pytest.raises(ValueError, match="rotation_weight: a number in"):
        TrainConfig(data="synthetic:8", out=Path("unused"), rotation_weight=weight)  # type: ignore[arg-type]
