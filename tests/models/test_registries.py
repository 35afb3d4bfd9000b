"""The name registries: `models.policy.POLICIES` (servo policies) and
`control.manipulation_point.SELECTORS` (manipulation-point methods, the `--mp-method` values).

Every registered name resolves, an unknown name fails with one line that lists the known ones,
and the oracle selector is chosen only by name (never by `auto`).
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import numpy as np
import pytest
import torch

import deformernet.control.manipulation_point as mp_module
from deformernet.commands.demo import DemoConfig
from deformernet.commands.realworld import ServoCommandConfig
from deformernet.config import to_dict
from deformernet.control.config import GraspArgs, GraspChoice
from deformernet.control.manipulation_point import (
    METHODS,
    SELECTORS,
    OracleSelector,
    SelectorRequest,
    build_selector,
    resolve_selector,
)
from deformernet.control.servo import ToolTargetOracle
from deformernet.evaluation.generalization import GeneralizationConfig
from deformernet.models.config import (
    DeformerNetConfig,
    EncoderConfig,
    KeypointConfig,
    MPPredictorConfig,
)
from deformernet.models.deformernet import MPRegressor
from deformernet.models.keypoints import KeypointNet, PinholeView
from deformernet.models.mp_predictor import MPPredictor
from deformernet.models.policy import POLICIES, ServoPolicy, make_policy, policy_entry

torch.set_num_threads(1)
TINY_ENCODER = EncoderConfig(
    num_points=128, npoints=(64, 16), nsamples=(8, 8), mlps=((16,), (16,), (32,))
)


@pytest.fixture
def models(tmp_path: Path) -> dict[str, Path]:
    """A tiny keypoint model, regressor and dense predictor, as the trainers write them."""
    torch.manual_seed(0)
    kp_cfg = KeypointConfig(num_keypoints=8, image_size=32, widths=(8, 16), center=(0, 0, 0.03))
    kp = KeypointNet(kp_cfg).save_pretrained(tmp_path / "kp", {"camera": to_dict(PinholeView())})
    reg = MPRegressor(DeformerNetConfig(encoder=TINY_ENCODER, head=(16,))).save_pretrained(
        tmp_path / "reg", {"labels": {"scale_from_metres": 1000.0}}
    )
    pred = MPPredictor(MPPredictorConfig(encoder=TINY_ENCODER)).save_pretrained(tmp_path / "pred")
    return {"keypoint": kp, "regression": reg, "predictor": pred}


def _request(models: dict[str, Path], shape: str = "cylinder") -> SelectorRequest:
    return SelectorRequest(
        shape,
        5,
        keypoint_checkpoint=models["keypoint"],
        regressor_checkpoint=models["regression"],
        predictor_checkpoint=models["predictor"],
    )


# -- policies ------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_every_registered_policy_resolves(name: str) -> None:
    factory = policy_entry(name).resolve()
    assert callable(factory)
    assert POLICIES[name].takes and POLICIES[name].summary


def test_the_registered_policies_fit_the_protocol() -> None:
    from deformernet.models.zoo import shipped_generalist

    policy = make_policy("deformernet", shipped_generalist("models"))
    assert isinstance(policy, ServoPolicy)

    class Robot:
        def tool_position(self) -> np.ndarray:
            return np.zeros(3)

    oracle = make_policy("oracle", Robot(), 0.01)
    assert isinstance(oracle, ToolTargetOracle) and isinstance(oracle, ServoPolicy)
    oracle.target = np.array([0.05, -0.002, 0.0])
    oracle.set_goal(np.zeros((100, 3)))
    np.testing.assert_allclose(oracle.predict(np.zeros((100, 3))), [0.01, -0.002, 0.0])


def test_an_unknown_policy_fails_with_one_line_naming_the_known_ones() -> None:
    with pytest.raises(ValueError) as err:
        make_policy("ppo")
    text = str(err.value)
    assert "\n" not in text and "'ppo'" in text
    assert all(name in text for name in POLICIES)


# -- manipulation-point selectors ------------------------------------------------------------------


def test_selector_names_are_the_cli_values() -> None:
    names = ("oracle", "keypoint", "regression", "predictor", "random")
    assert METHODS == tuple(SELECTORS) == names
    hint = typing.get_type_hints(GraspChoice)["mp_method"]
    assert set(typing.get_args(hint)) == {"auto", *SELECTORS}
    for config in (DemoConfig, GeneralizationConfig, ServoCommandConfig):  # one shared block
        assert typing.get_type_hints(config, include_extras=True)["grasp"] == GraspArgs


@pytest.mark.parametrize("name", METHODS)
def test_every_registered_selector_resolves(name: str, models: dict[str, Path]) -> None:
    selector, method, note = build_selector(name, _request(models))
    assert method == name and selector.method == name and isinstance(selector, SELECTORS[name])
    assert note and "\n" not in note


def test_an_unknown_selector_fails_with_one_line_naming_the_known_ones() -> None:
    with pytest.raises(ValueError) as err:
        resolve_selector("best", "box", 5)
    text = str(err.value)
    assert "\n" not in text and "'best'" in text and "auto" in text
    assert all(name in text for name in SELECTORS)


def test_the_oracle_is_chosen_only_by_name(models: dict[str, Path], monkeypatch) -> None:
    sel, method, _ = build_selector("oracle", SelectorRequest("box", 5))
    assert isinstance(sel, OracleSelector) and method == "oracle"
    assert resolve_selector("oracle", "box", 5)[:2] == (None, "oracle")  # keep the goal's grasp
    for given in ("predictor", "keypoint", "regression"):
        only = {k: (v if k == given else None) for k, v in models.items()}
        sel, method, _ = build_selector("auto", _request(only))
        assert method == given and not isinstance(sel, OracleSelector)
    for name in ("shipped_checkpoint", "shipped_generalist"):
        monkeypatch.setattr(mp_module, name, lambda *args: None)
    empty = dataclasses.replace(
        _request(models),
        keypoint_checkpoint=None,
        regressor_checkpoint=None,
        predictor_checkpoint=None,
    )
    with pytest.raises(FileNotFoundError, match="--mp-method oracle"):
        build_selector("auto", empty)  # nothing to use: an error, not the oracle
