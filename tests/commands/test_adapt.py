"""`deformernet adapt` end to end at a tiny size: your mesh, your calibrated camera, the
before/after table, model folders that load, and a rerun that resumes instead of redoing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from deformernet.commands.adapt import AdaptConfig, bench_world, run_adapt
from deformernet.robots.calibration import Calibration
from deformernet.sim.objects import ObjectChoice, ObjectOptions
from deformernet.sim.scene import camera_pose

# the default simulated camera, written as a real calibration would store it (OpenCV axes)
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


def _calibration(path: Path, position=(0.20, -0.30, 0.30)) -> Path:
    from deformernet.sim.scene import CameraConfig

    pos, rot = camera_pose(CameraConfig(position=position))
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot @ _GL_TO_CV, pos
    return Calibration(camera_to_robot=m).save(path)


def _mesh(path: Path) -> Path:
    mesh = trimesh.creation.box(extents=(0.07, 0.12, 0.03)).subdivide()
    trimesh.smoothing.filter_taubin(mesh, iterations=3)
    mesh.export(path)
    return path


def test_the_calibration_places_the_simulated_camera(tmp_path):
    cal = _calibration(tmp_path / "cal.json")
    cfg = AdaptConfig(out=tmp_path / "o", calibration=cal, camera_preset="realsense-d435")
    cam = bench_world(cfg).scene.camera
    pos, rot = camera_pose(cam)
    from deformernet.sim.scene import CameraConfig

    want_pos, want_rot = camera_pose(CameraConfig(position=(0.20, -0.30, 0.30)))
    assert np.allclose(pos, want_pos) and np.allclose(rot, want_rot, atol=1e-9)
    assert (cam.width, cam.height) == (320, 180)
    with pytest.raises(ValueError, match="--camera-preset: unknown"):
        bench_world(AdaptConfig(out=tmp_path / "o", camera_preset="kinect-9"))
    with pytest.raises(FileNotFoundError, match="--calibration"):
        bench_world(AdaptConfig(out=tmp_path / "o", calibration=tmp_path / "none.json"))


def test_adapt_runs_every_stage_and_resumes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    organ = ObjectOptions(object=str(_mesh(tmp_path / "organ.stl")), fixed="y<15%", mesh_units="m")
    cfg = AdaptConfig(
        out=tmp_path / "bench",
        object=ObjectChoice(obj=organ, target_vertices=150),
        calibration=_calibration(tmp_path / "cal.json"),
        pairs=2,
        targets=1,
        epochs=1,
        mp_epochs=1,
        max_steps_per_epoch=2,
        eval_objects=1,
        eval_goals=1,
        progress=False,
    )
    res = run_adapt(cfg)
    out = cfg.out
    for name in ("before", "after"):
        (group,) = res["table"][name]
        assert "organ" in group
        assert (
            res["table"][name][group]["success_0.2"]["evaluated"]
            + res["table"][name][group]["success_0.2"]["start_below"]
            == 1
        )
    assert (out / "card.md").read_text().startswith("# Adapted models")
    assert json.loads((out / "adapt.json").read_text())["models"]["deformernet"] == str(
        out / "deformernet"
    )
    import deformernet
    from deformernet.control.manipulation_point import load_predictor_selector

    deformernet.load_policy(out / "deformernet" / "best")
    load_predictor_selector(out / "mp_predictor")
    before = json.loads((out / "eval_before" / "results.json").read_text())
    assert "predictor" in before["manipulation_point"] and before["oracle_beside"] is not None
    # a rerun trains nothing again and re-uses every finished episode
    import deformernet.commands.adapt as adapt

    monkeypatch.setattr(adapt, "run_training", lambda *a, **k: pytest.fail("retrained"))
    monkeypatch.setattr(adapt, "train_mp_predictor", lambda *a, **k: pytest.fail("retrained"))
    again = run_adapt(cfg)
    assert again["table"] == res["table"]
