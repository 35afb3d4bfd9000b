"""The trainers share one `Schedule` and its checks, each naming the bad option."""

from __future__ import annotations

from pathlib import Path

import pytest

from deformernet.training.config import (
    KeypointTrainConfig,
    LoopOptions,
    MPPredictorTrainConfig,
    MPRegressorTrainConfig,
    Schedule,
    TrainConfig,
)

CONFIGS = [TrainConfig, KeypointTrainConfig, MPRegressorTrainConfig, MPPredictorTrainConfig]
BAD = [
    ("epochs", 0),
    ("batch_size", 0),
    ("lr_step_epochs", 0),
    ("lr", 0.0),
    ("lr", float("nan")),
    ("lr_gamma", -1.0),
    ("val_fraction", 1.0),
    ("max_steps_per_epoch", 0),
]


@pytest.mark.parametrize(("name", "value"), BAD, ids=lambda v: str(v))
def test_bad_schedule_is_rejected_by_name(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"^{name}: "):
        Schedule(**{name: value}).validate()


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_trainer_checks_its_schedule(cls: type) -> None:
    with pytest.raises(ValueError, match="^epochs: "):
        cls(data="d", out=Path("o"), schedule=Schedule(epochs=0))


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_defaults_pass(cls: type) -> None:
    cls(data="d", out=Path("o"))


def test_own_limits_stay() -> None:
    with pytest.raises(ValueError, match="^micro_batch: "):
        TrainConfig(data="d", out=Path("o"), loop=LoopOptions(micro_batch=0))
    with pytest.raises(ValueError, match="^label_scale: "):
        MPRegressorTrainConfig(data="d", out=Path("o"), label_scale=0.0)
    with pytest.raises(ValueError, match="^max_val_examples: "):
        MPPredictorTrainConfig(data="d", out=Path("o"), max_val_examples=0)
    with pytest.raises(ValueError, match="^swap: "):
        KeypointTrainConfig(data="d", out=Path("o"), swap=2.0)
