"""Calibration inputs in the wrong units or too poor to fit are refused in one line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deformernet.commands.calibrate import main as main_calibrate
from deformernet.commands.capture import main as main_capture
from deformernet.geometry.io import write_cloud
from deformernet.robots.calibration import Calibration


def _pairs(tmp_path, scale=1.0):
    rng = np.random.default_rng(0)
    cam = rng.uniform(-0.1, 0.1, (6, 3)) + [0, 0, 0.5]
    rob = cam + [0.1, 0.2, -0.3]
    path = tmp_path / "pairs.json"
    path.write_text(json.dumps({"camera": (cam * scale).tolist(), "robot": (rob * scale).tolist()}))
    return path


def _table(tmp_path, points):
    return write_cloud(tmp_path / "table.ply", np.asarray(points, dtype=np.float64))


def test_a_collinear_table_cloud_is_refused_in_one_line(tmp_path):
    line = np.stack([np.linspace(0, 0.5, 200), np.zeros(200), np.full(200, 0.6)], axis=1)
    argv = ["--pairs", str(_pairs(tmp_path)), "--table-cloud", str(_table(tmp_path, line))]
    with pytest.raises(ValueError, match=r"^table cloud: its points lie on a line"):
        main_calibrate([*argv, "--out", str(tmp_path / "cal.json")])
    assert not (tmp_path / "cal.json").exists()


def test_a_three_point_table_cloud_is_too_few_for_a_plane(tmp_path):
    pts = [[0, 0, 0.6], [0.1, 0, 0.6], [0, 0.1, 0.6]]
    argv = ["--pairs", str(_pairs(tmp_path)), "--table-cloud", str(_table(tmp_path, pts))]
    with pytest.raises(ValueError, match=r"^table cloud: has 3 distinct points .* at least 50"):
        main_calibrate([*argv, "--out", str(tmp_path / "cal.json")])
    assert not (tmp_path / "cal.json").exists()


def test_pairs_in_millimetres_are_refused_with_the_units_hint(tmp_path):
    with pytest.raises(ValueError, match=r"millimetres\? divide by 1000"):
        main_calibrate(
            ["--pairs", str(_pairs(tmp_path, 1000.0)), "--out", str(tmp_path / "c.json")]
        )


def _calibration_file(tmp_path, translation_m):
    t = np.eye(4)
    t[:3, 3] = translation_m
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"version": 1, "camera_to_robot": t.tolist()}))
    return path


def test_a_calibration_file_in_millimetres_is_refused_with_the_units_hint(tmp_path):
    path = _calibration_file(tmp_path, [240.0, -270.0, 270.0])
    with pytest.raises(ValueError, match=r"^calibration .*: .* 4\d\d m from the origin.*metres"):
        Calibration.load(path)


def test_capture_refuses_a_calibration_in_millimetres_before_writing(tmp_path):
    path = _calibration_file(tmp_path, [240.0, -270.0, 270.0])
    out = tmp_path / "goal.ply"
    with pytest.raises(ValueError, match="millimetres"):
        main_capture(["--camera", "recorded", "--calibration", str(path), "--out", str(out)])
    assert not out.exists()


def test_a_calibration_in_metres_still_loads(tmp_path):
    cal = Calibration.load(_calibration_file(tmp_path, [0.24, -0.27, 0.27]))
    assert np.allclose(cal.camera_position, [0.24, -0.27, 0.27])


def test_a_calibration_file_whose_residual_says_millimetres_is_refused(tmp_path):
    path = _calibration_file(tmp_path, [0.24, -0.27, 0.27])
    raw = json.loads(path.read_text())
    raw["residual_mm"] = {"mean": 2500.0, "max": 4000.0, "rms": 2600.0}
    path.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=r"^calibration .*residual is 4000 mm.*other units"):
        Calibration.load(path)
