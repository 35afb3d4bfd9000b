"""`servo` refuses options it would ignore, before any model or simulator loads."""

from __future__ import annotations

import pytest

from deformernet.commands import realworld


@pytest.fixture
def no_model(monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("a model was loaded")

    monkeypatch.setattr(realworld, "_load_policy", never)


@pytest.mark.parametrize("option", ["--sensor.record", "--sensor.recording"])
def test_sensor_folders_are_refused_with_the_simulated_camera(tmp_path, no_model, option):
    argv = [option, str(tmp_path / "frames"), "--out", str(tmp_path / "out")]
    with pytest.raises(ValueError, match=rf"^{option}: only the built-in cameras .* simulated"):
        realworld.main_servo(argv)


def test_sensor_record_is_refused_with_a_replay(tmp_path, no_model):
    argv = ["--replay", str(tmp_path), "--sensor.record", str(tmp_path / "f")]
    with pytest.raises(ValueError, match=r"^--sensor.record: .* not --replay"):
        realworld.main_servo([*argv, "--out", str(tmp_path / "out")])
