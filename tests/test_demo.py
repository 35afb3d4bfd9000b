import json

import pytest

from deformernet.cli import main
from deformernet.models.zoo import shipped_checkpoint


@pytest.mark.skipif(shipped_checkpoint("box", 5) is None, reason="no shipped box model")
def test_demo_one_goal_end_to_end(tmp_path):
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
    assert (out / "episode.gif").stat().st_size > 0
    assert (out / "goal_0_before_after.png").stat().st_size > 0


def test_shipped_box_model_is_present():
    """The package ships a box 5 kPa model, so every command has one without training."""
    path = shipped_checkpoint("box", 5)
    assert path is not None
    cfg = json.loads((path / "config.json").read_text())
    assert cfg["model_card"]["training_data"]["trajectories"] > 0
