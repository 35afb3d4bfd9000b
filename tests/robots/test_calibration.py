"""Camera-to-robot calibration: Kabsch on noisy tool-tip pairs, the table plane, the JSON file
and the `deformernet calibrate` command."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deformernet.cli import main as cli_main
from deformernet.geometry.io import write_cloud
from deformernet.robots.calibration import (
    CalibrateConfig,
    Calibration,
    calibrate_from_pairs,
    read_pairs,
    rigid_transform,
    run_calibrate,
    transform_points,
)


def known_transform() -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("xyz", [170.0, -12.0, 35.0], degrees=True).as_matrix()
    t[:3, 3] = [0.31, -0.12, 0.58]
    return t


def noisy_pairs(n: int, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    cam = rng.uniform([-0.1, -0.1, 0.4], [0.1, 0.1, 0.7], size=(n, 3))
    rob = transform_points(known_transform(), cam) + rng.normal(0, noise, size=(n, 3))
    return cam, rob


def test_kabsch_recovers_a_known_transform_from_noisy_pairs():
    cam, rob = noisy_pairs(12, noise=0.001)  # 1 mm tool-tip noise
    t, res = rigid_transform(cam, rob)
    truth = known_transform()
    angle = np.degrees(
        np.linalg.norm(Rotation.from_matrix(t[:3, :3] @ truth[:3, :3].T).as_rotvec())
    )
    assert angle < 0.5
    # the translation is the camera origin, ~0.6 m from the points: small rotation errors show
    # up there; in the workspace the fitted map is within 1.5 mm of the true one
    assert np.linalg.norm(t[:3, 3] - truth[:3, 3]) < 5e-3
    err = np.linalg.norm(transform_points(t, cam) - transform_points(truth, cam), axis=1)
    assert err.max() < 1.5e-3
    # residuals are reported and are of the order of the noise (sqrt(3) * 1 mm per pair)
    assert res.shape == (12,)
    assert 0.5e-3 < res.mean() < 2.5e-3
    # exact pairs -> exact transform, zero residual
    t0, r0 = rigid_transform(cam, transform_points(truth, cam))
    np.testing.assert_allclose(t0, truth, atol=1e-9)
    assert r0.max() < 1e-9


def test_kabsch_rejects_bad_pairs():
    cam, rob = noisy_pairs(5, 0.0)
    with pytest.raises(ValueError, match="at least 3 pairs"):
        rigid_transform(cam[:2], rob[:2])
    with pytest.raises(ValueError, match="same shape"):
        rigid_transform(cam, rob[:4])
    line = np.outer(np.linspace(0, 1, 5), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        rigid_transform(line, line)
    # a reflection is never returned: mirrored targets give a proper rotation
    t, _ = rigid_transform(cam, cam * [1, 1, -1])
    assert np.linalg.det(t[:3, :3]) > 0


def test_calibration_with_table_plane_and_file_round_trip(tmp_path):
    truth = known_transform()
    cam, rob = noisy_pairs(8, 0.0)  # exact pairs: the plane error is the plane fit's alone
    # a table cloud in the camera frame: the robot-frame plane z = 0.02 seen by the camera
    rng = np.random.default_rng(1)
    table_robot = np.c_[rng.uniform(-0.2, 0.4, (3000, 2)), np.full(3000, 0.02)]
    inv = np.linalg.inv(truth)
    table_cam = transform_points(inv, table_robot) + rng.normal(0, 0.0005, (3000, 3))
    cal = calibrate_from_pairs(cam, rob, table_cam)
    assert cal.pairs == 8 and cal.residual_mm["max"] < 1e-6
    a, b, c, d = cal.table_plane
    # normal points up (to the camera side) and the height is 2 cm, within 1 mm
    assert c > 0.999 and abs(-d - 0.02) < 1e-3
    path = cal.save(tmp_path / "calibration.json")
    back = Calibration.load(path)
    np.testing.assert_allclose(back.camera_to_robot, cal.camera_to_robot)
    np.testing.assert_allclose(back.table_plane, cal.table_plane)
    assert back.residual_mm == cal.residual_mm


def test_calibration_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        Calibration.load(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"camera_to_robot": np.ones((4, 4)).tolist()}))
    with pytest.raises(ValueError, match=r"bad.json: .*last row"):
        Calibration.load(bad)
    bad.write_text(
        json.dumps({"camera_to_robot": (2 * np.eye(4) - np.diag([0, 0, 0, 1.0])).tolist()})
    )
    with pytest.raises(ValueError, match="not a rotation"):
        Calibration.load(bad)
    bad.write_text("{")
    with pytest.raises(ValueError, match="not JSON"):
        Calibration.load(bad)


def test_calibrate_command(tmp_path, capsys):
    cam, rob = noisy_pairs(6, 0.0005)
    pairs = tmp_path / "pairs.json"
    pairs.write_text(
        json.dumps(
            [{"camera": c.tolist(), "robot": r.tolist()} for c, r in zip(cam, rob, strict=True)]
        )
    )
    csv = tmp_path / "pairs.csv"
    np.savetxt(csv, np.c_[cam, rob], delimiter=",")
    np.testing.assert_allclose(read_pairs(csv)[1], read_pairs(pairs)[1])
    rng = np.random.default_rng(2)
    table = transform_points(
        np.linalg.inv(known_transform()), np.c_[rng.uniform(-0.2, 0.2, (2000, 2)), np.zeros(2000)]
    )
    write_cloud(tmp_path / "table.ply", table)
    out = tmp_path / "cal.json"
    rc = cli_main(
        [
            "calibrate",
            "--pairs",
            str(pairs),
            "--table-cloud",
            str(tmp_path / "table.ply"),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "residual mean" in text and "table plane" in text
    cal = Calibration.load(out)
    assert np.linalg.norm(cal.camera_to_robot[:3, 3] - known_transform()[:3, 3]) < 3e-3
    # a wrong pair (units in mm) is refused with the residual named
    rob_bad = rob.copy()
    rob_bad[0] *= 1000
    np.savetxt(csv, np.c_[cam, rob_bad], delimiter=",")
    with pytest.raises(ValueError, match="largest residual"):
        run_calibrate(CalibrateConfig(pairs=csv, out=tmp_path / "x.json"))
    assert not (tmp_path / "x.json").exists()
