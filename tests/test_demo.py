import json

import pytest

from deformernet.cli import main
from deformernet.models.zoo import shipped_checkpoint


def test_demo_one_goal_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--goals", "1", "--out", str(out), "--target-vertices", "300"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert len(res["goals"]) == 1
    g = res["goals"][0]
    for k in (
        "initial_chamfer_mm",
        "final_chamfer_mm",
        "initial_chamfer_paper",
        "final_chamfer_paper",
        "steps",
        "seconds",
    ):
        assert k in g
    assert g["final_chamfer_mm"] < g["initial_chamfer_mm"]
    assert g["mp_method"] in ("keypoint", "regression", "oracle")
    assert res["manipulation_point"].startswith(g["mp_method"])
    # The grasp is chosen from the two views by the shipped regressor: close to the point that
    # made the goal, and the table shows how close.
    assert g["mp_method"] == "regression" and g["mp_error_mm"] < 30.0
    assert "grasp error mm" in capsys.readouterr().out
    assert (out / "episode.gif").stat().st_size > 0
    assert (out / "goal_0_before_after.png").stat().st_size > 0


@pytest.mark.parametrize("shape", ["box", "cylinder", "hemisphere"])
def test_a_model_ships_for_every_primitive(shape):
    """The package ships a 5 kPa model per primitive, each with its model card."""
    path = shipped_checkpoint(shape, 5)
    assert path is not None, f"no {shape} 5 kPa model ships"
    cfg = json.loads((path / "config.json").read_text())
    card = cfg["model_card"]
    assert card["object_type"] == f"{shape}_5kpa"
    assert card["training_data"]["trajectories"] > 0 and card["training_data"]["command"]
    assert card["training"]["command"] and card["training"]["wall_seconds"] > 0
    assert f"{shape}_5kpa/inside" in card["evaluation"]["summary"]
    assert (path / "model.safetensors").stat().st_size < 8 * 2**20
