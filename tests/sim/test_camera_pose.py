"""Camera: extrinsics as look-at + roll, quaternion, 4x4 matrix and calibration file give the same
image; pinhole intrinsics and presets agree between the renderer and the unprojection; seeded
per-episode jitter; the default camera is unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deformernet.geometry.surface import distance_to_surface
from deformernet.sim.objects import ObjectSpec
from deformernet.sim.scene import (
    CAMERA_PRESETS,
    CameraConfig,
    SceneConfig,
    _camera_xml,
    camera_pose,
    look_at_xyaxes,
)
from deformernet.sim.world import SimWorld, WorldConfig

OBJ = ObjectSpec(target_vertices=200)


def _view(cam: CameraConfig, seed: int = 0):
    world = SimWorld(WorldConfig(scene=SceneConfig(camera=cam), settle_time=0.3))
    try:
        world.reset(OBJ, seed=seed)
        depth, seg = world.camera.render_depth_and_segmentation(world.data)
        obs = world.observe()
        cid = world.scene.camera_id
        pose = (world.data.cam_xpos[cid].copy(), world.data.cam_xmat[cid].reshape(3, 3).copy())
        faces = world.scene.mesh.boundary_faces()
        verts = world.vertex_positions()
        uv = world.project_to_image(obs.raw_cloud)
        return depth, seg, obs, pose, (verts, faces), uv
    finally:
        world.close()


def test_default_camera_xml_is_the_original() -> None:
    cam = CameraConfig()
    xy = look_at_xyaxes(np.array(cam.position), np.array(cam.target))
    old = (
        f'<camera name="depth_cam" pos="{" ".join(map(str, cam.position))}"\n'
        f'            xyaxes="{" ".join(f"{v:.6f}" for v in xy)}" fovy="{cam.fovy}"/>'
    )
    assert _camera_xml(cam) == old
    assert cam.intrinsics() == pytest.approx((246.0, 246.0, 128.0, 128.0), abs=0.2)


def test_matrix_quaternion_lookat_roll_and_pose_file_give_the_same_image(tmp_path: Path) -> None:
    look = CameraConfig(position=(0.22, -0.25, 0.30), target=(0.0, 0.02, 0.02), roll_deg=12.0)
    pos, rot = camera_pose(look)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, pos
    quat_xyzw = Rotation.from_matrix(rot).as_quat()
    quat = tuple(float(v) for v in np.roll(quat_xyzw, 1))  # (w, x, y, z)
    cv = m.copy()
    cv[:3, :3] = rot @ np.diag([1.0, -1.0, -1.0])  # the same pose in OpenCV camera axes
    calib = tmp_path / "calib.json"
    calib.write_text(json.dumps({"T_world_camera": cv.tolist()}))
    configs = {
        "look-at+roll": look,
        "matrix": CameraConfig(matrix=tuple(m.ravel())),
        "quaternion": CameraConfig(position=pos.tolist(), quaternion=quat),
        "pose_file(opencv)": CameraConfig(pose_file=calib, frame="opencv"),
    }
    views = {k: _view(c) for k, c in configs.items()}
    d0, s0, _, (p0, r0), _, _ = views["look-at+roll"]
    assert np.allclose(r0, rot, atol=1e-6) and np.allclose(p0, pos)
    # The roll really turned the image: it differs from the un-rolled look-at.
    d_plain = _view(CameraConfig(position=look.position, target=look.target))[0]
    assert np.abs(d_plain - d0).max() > 0.01
    for name, (d, s, _, (p, r), _, _) in views.items():
        assert np.allclose(p, p0, atol=1e-9) and np.allclose(r, r0, atol=1e-6), name
        assert (s[..., 0] == s0[..., 0]).mean() > 0.999, name
        assert np.abs(d - d0).max() < 1e-4, name


def test_pinhole_intrinsics_match_the_renderer() -> None:
    cam = CameraConfig(fx=280.0, fy=240.0, cx=140.0, cy=110.0)
    _, seg, obs, _, (verts, faces), uv = _view(cam)
    # Unprojected points lie on the object surface: rays and renderer share the intrinsics.
    dist = distance_to_surface(obs.raw_cloud, verts, faces)
    assert np.percentile(dist, 95) < 1.5e-3, np.percentile(dist, 95)
    # And `project` sends them back to the object's own pixels.
    ij = np.floor(uv).astype(int)
    assert np.mean(obs.mask[ij[:, 1], ij[:, 0]]) > 0.99
    # A wrong principal point would show: shifting cx moves the image.
    shifted = _view(CameraConfig(fx=280.0, fy=240.0, cx=100.0, cy=110.0))[2]
    assert abs(shifted.mask.nonzero()[1].mean() - obs.mask.nonzero()[1].mean()) > 20


def test_presets_fill_intrinsics_and_render() -> None:
    assert set(CAMERA_PRESETS) == {"azure-kinect-nfov", "realsense-d435", "realsense-d405"}
    cam = CameraConfig(preset="realsense-d435", preset_scale=0.25)
    assert (cam.width, cam.height) == (320, 180)
    assert cam.fx == pytest.approx(160 / np.tan(np.radians(43.5)))
    assert cam.fy == pytest.approx(90 / np.tan(np.radians(29.0)))
    kinect = CameraConfig(preset="azure-kinect-nfov")
    assert (kinect.width, kinect.height) == (640, 576)
    _, _, obs, _, (verts, faces), _ = _view(cam)
    assert np.percentile(distance_to_surface(obs.raw_cloud, verts, faces), 95) < 2e-3
    with pytest.raises(ValueError, match="camera.preset: unknown"):
        CameraConfig(preset="webcam")


def test_jitter_is_seeded_per_episode_and_off_by_default() -> None:
    base = CameraConfig(position=(0.24, -0.27, 0.27))
    p_default = _view(base)[3][0]
    assert np.allclose(p_default, base.position)
    cam = CameraConfig(jitter_mm=5.0, jitter_deg=2.0)
    (pa, ra), (pb, rb), (pc, rc) = (_view(cam, s)[3] for s in (1, 1, 2))
    assert np.array_equal(pa, pb) and np.array_equal(ra, rb)
    assert not np.allclose(pa, pc)
    assert np.abs(pa - p_default).max() <= 0.005 + 1e-12
    angle = np.degrees(np.arccos(np.clip((np.trace(ra.T @ _view(base)[3][1]) - 1) / 2, -1, 1)))
    assert 0 < angle <= 2.0 + 1e-6


def test_bad_camera_options_name_themselves(tmp_path: Path) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3")
    cases = [
        (CameraConfig(pose_file=bad), "camera.pose_file: .* holds no 4x4 matrix"),
        (CameraConfig(matrix=tuple(np.eye(4).ravel() * 2)), "last row|orthonormal"),
        (CameraConfig(quaternion=(0.0, 0.0, 0.0, 0.0)), "camera.quaternion"),
        (CameraConfig(quaternion=(1.0, 0, 0, 0), roll_deg=3.0), "look-at pose"),
        (CameraConfig(fy=200.0), "camera.fx"),
        (CameraConfig(jitter_mm=-1.0), "camera.jitter_mm"),
        (CameraConfig(target=(0.24, -0.27, 0.27)), "camera.target"),
    ]
    for cam, msg in cases:
        with pytest.raises(ValueError, match=msg):
            cam.validate()


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"position": (float("nan"), 0.0, 0.3)}, "camera.position: contains NaN"),
        ({"target": (0.0, float("inf"), 0.0)}, "camera.target: contains NaN"),
        ({"matrix": (float("nan"),) + (0.0,) * 15}, "camera.matrix: contains NaN"),
    ],
)
def test_nan_or_inf_in_a_camera_pose_is_named_as_such(kw, message):
    with pytest.raises(ValueError, match=message):
        CameraConfig(**kw).validate()
