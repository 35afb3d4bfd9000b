"""Data generated with the fast paths has the statistics of the previous path on the same seeds."""

import json
from pathlib import Path

import numpy as np
import pytest

from deformernet.data.config import GenerateConfig
from deformernet.data.generate import run_generate
from deformernet.sim.objects import ObjectChoice
from deformernet.sim.world import WorldConfig
from tests.sim.dh_reference import dh_kinematics


def generate(out: Path, world: WorldConfig) -> dict:
    cfg = GenerateConfig(
        out=out,
        pairs=2,
        targets=2,
        object=ObjectChoice(target_vertices=150),
        displacement_scale=0.3,
        progress=False,
        world=world,
    )
    run_generate(cfg)
    return json.loads((out / "meta.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("speed_data")
    base = {"hold_time": 0.2, "settle_time": 0.5}
    with dh_kinematics():  # in-process (one worker): the generic DH kinematics
        previous = generate(root / "prev", WorldConfig(**base))
    return {
        "previous": previous,
        "closed_form": generate(root / "fast", WorldConfig(**base)),
        "hold_until_still": generate(root / "still", WorldConfig(hold_until_still=True, **base)),
    }


def test_closed_form_kinematics_leave_the_data_unchanged(runs):
    prev, fast = runs["previous"], runs["closed_form"]
    assert fast["counts"]["reached_fraction"] == prev["counts"]["reached_fraction"]
    assert fast["counts"]["checkpoints"] == prev["counts"]["checkpoints"]
    a, b = prev["label_stats"], fast["label_stats"]
    assert a["pairs"] == b["pairs"] > 0
    for key in ("mean", "std", "abs_max"):
        np.testing.assert_allclose(b[key], a[key], atol=1e-9)


def test_hold_until_still_keeps_the_label_distribution(runs):
    prev, still = runs["previous"], runs["hold_until_still"]
    assert still["counts"]["reached_fraction"] == prev["counts"]["reached_fraction"]
    assert still["counts"]["checkpoints"] == prev["counts"]["checkpoints"]
    a, b = prev["label_stats"], still["label_stats"]
    assert a["pairs"] == b["pairs"] > 0
    # Labels are tool displacements: the tool path is the same, the object's rest differs
    # by far less than the 3 mm move tolerance.
    for key in ("mean", "std", "abs_max"):
        np.testing.assert_allclose(b[key], a[key], atol=5e-4)
