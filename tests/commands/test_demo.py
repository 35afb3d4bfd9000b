import json

import pytest

from deformernet.cli import main
from deformernet.models.policy import load_policy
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
    assert res["manipulation_point"].startswith(g["mp_method"])
    # The grasp is chosen from the two views by the shipped dense predictor (never the oracle):
    # close to the point that made the goal, and the table shows how close.
    assert g["mp_method"] == "predictor" and g["mp_error_mm"] < 30.0
    assert "grasp error mm" in capsys.readouterr().out
    assert (out / "episode.gif").stat().st_size > 0
    assert (out / "goal_0_before_after.png").stat().st_size > 0


@pytest.mark.parametrize("shape", ["box", "cylinder", "hemisphere"])
def test_a_model_ships_for_every_primitive(shape):
    """The package ships a 5 kPa model per primitive: it loads as a servo model of the released
    architecture and stays small. What it does on regenerated goals is checked in
    tests/test_shipped_models.py (its card's numbers are not re-read here)."""
    path = shipped_checkpoint(shape, 5)
    assert path is not None, f"no {shape} 5 kPa model ships"
    assert path.name == f"{shape}_5kpa"
    policy = load_policy(path)
    assert policy.model.num_parameters == 1_466_836
    assert (path / "model.safetensors").stat().st_size < 8 * 2**20
