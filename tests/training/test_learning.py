"""The real learning check, on the shipped box 5 kPa model and regenerated data.

Data generation is a pure function of the config, the seed and the pair index, so generating
the first 12 pairs with the training data's own config reproduces the first 120 of its 600
trajectories; the checkpoint lists which of them formed its validation split.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from deformernet.config import from_dict
from deformernet.data.config import GenerateConfig
from deformernet.data.generate import run_generate
from deformernet.evaluation.model_error import heldout_error
from deformernet.models.checkpoint import resolve_pretrained
from deformernet.models.pretrained import read_pretrained_config
from deformernet.models.zoo import shipped_checkpoint
from tests.data._helpers import tiny_generate_config

HELD_OUT_SEED = 4242


def _training_data_config(checkpoint: Path) -> GenerateConfig:
    config = read_pretrained_config(resolve_pretrained(checkpoint))
    return from_dict(GenerateConfig, config["data"]["generate_config"])


@pytest.mark.slow
def test_shipped_model_beats_predicting_the_mean_on_its_validation_split(tmp_path: Path) -> None:
    checkpoint = shipped_checkpoint("box", 5)
    assert checkpoint is not None, "no box 5 kPa model ships"
    train_cfg = _training_data_config(checkpoint)
    cfg = dataclasses.replace(
        train_cfg, out=tmp_path / "first_pairs", pairs=12, workers=2, progress=False
    )
    result = heldout_error(checkpoint, run_generate(cfg), split="val")
    assert result["trajectories"] >= 10 and result["pairs"] >= 50, result
    # Validation error at most 30 % of predicting the training labels' mean.
    assert result["rmse_over_mean_baseline"] <= 0.30, result


@pytest.mark.slow
def test_shipped_model_beats_predicting_the_mean_on_new_objects(tmp_path: Path) -> None:
    """New objects and grasps (another seed): harder than the trajectory-level validation
    split, whose trajectories share objects with training ones (0.373 measured,
    docs/performance.md)."""
    checkpoint = shipped_checkpoint("box", 5)
    assert checkpoint is not None
    train_cfg = _training_data_config(checkpoint)
    assert train_cfg.seed != HELD_OUT_SEED
    cfg = dataclasses.replace(
        train_cfg, out=tmp_path / "heldout", pairs=6, seed=HELD_OUT_SEED, workers=2,
        progress=False,
    )  # fmt: skip
    result = heldout_error(checkpoint, run_generate(cfg))
    assert result["pairs"] >= 150
    assert result["rmse_over_mean_baseline"] <= 0.5, result


def test_heldout_error_rejects_bad_input(tmp_path: Path) -> None:
    checkpoint = shipped_checkpoint("box", 5)
    assert checkpoint is not None
    with pytest.raises(FileNotFoundError, match="no such dataset"):
        heldout_error(checkpoint, tmp_path / "nope")
    with pytest.raises(ValueError, match="split"):
        heldout_error(checkpoint, tmp_path, split="train")


def test_split_val_uses_exactly_the_checkpoints_validation_trajectories(tmp_path: Path) -> None:
    import json

    from deformernet.models.config import DeformerNetConfig, EncoderConfig
    from deformernet.training.config import Compute, LoopOptions, Schedule, TrainConfig
    from deformernet.training.train import run_training

    data = run_generate(tiny_generate_config(tmp_path / "data", pairs=3))
    tiny = DeformerNetConfig(
        encoder=EncoderConfig(
            num_points=1024, npoints=(32, 8), nsamples=(8, 8), mlps=((16,), (32,), (64,))
        ),
        head=(32, 16, 8),
    )
    run = run_training(
        TrainConfig(data=str(data), out=tmp_path / "run", model=tiny,
                    schedule=Schedule(epochs=1, batch_size=4, val_fraction=0.34),
                    compute=Compute(progress=False),
                    loop=LoopOptions(precompute_geometry=True, tune_malloc=True))
    )  # fmt: skip
    config = json.loads((run / "best" / "config.json").read_text())
    val = heldout_error(run / "best", data, split="val")
    every = heldout_error(run / "best", data)
    assert val["pairs"] == config["data"]["pairs"]["val"] > 0
    assert val["trajectories"] == len(config["data"]["val_trajectories"])
    assert every["pairs"] == val["pairs"] + config["data"]["pairs"]["train"]
    # The same numbers the trainer logged for its validation split.
    assert val["rmse_mm"] == pytest.approx(config["metrics"]["val_rmse_mm"], rel=1e-5)
    assert val["mean_baseline_rmse_mm"] == pytest.approx(
        config["metrics"]["val_mean_baseline_rmse_mm"], rel=1e-5
    )
