"""Depth cameras: the pinhole/extrinsic maths on synthetic frames, recorded-frame round trips,
the optional-extra guards, and (marked `hardware`) the real sensors when one is attached."""

from __future__ import annotations

import importlib
import importlib.util

import numpy as np
import pytest

from deformernet.geometry.io import Intrinsics
from deformernet.perception.segmentation import SegmentationConfig
from deformernet.robots.calibration import Calibration
from deformernet.robots.cameras import (
    DepthCamera,
    Frame,
    RecordedCamera,
    SensorConfig,
    make_camera,
    require_extra,
    unproject_depth,
)
from deformernet.robots.interface import Camera

K = Intrinsics(fx=525.0, fy=520.0, cx=161.3, cy=119.7)
H, W = 240, 320


def rot(axis: str, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def camera_pose() -> np.ndarray:
    """Camera 0.7 m above the table, looking down, tilted 20 degrees, yawed 30 degrees."""
    t = np.eye(4)
    # camera z (optical axis) points down (-z world), rotated about world z and tilted
    t[:3, :3] = rot("z", 30) @ rot("x", 180 + 20)
    t[:3, 3] = [0.12, -0.05, 0.70]
    return t


def render_plane(
    pose: np.ndarray, normal: np.ndarray, offset: float, scale: float = 0.001
) -> np.ndarray:
    """Depth image (sensor units) of the world plane n.x + offset = 0 seen from `pose`."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays_c = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    r, o = pose[:3, :3], pose[:3, 3]
    rays_w = rays_c @ r.T  # direction per unit camera depth z
    z = -(normal @ o + offset) / (rays_w @ normal)
    z[(z <= 0) | ~np.isfinite(z)] = 0.0
    return np.round(z / scale).astype(np.uint16)


def add_box(depth: np.ndarray, value_mm: int) -> np.ndarray:
    d = depth.copy()
    d[90:150, 120:200] = value_mm
    return d


class SyntheticCamera(DepthCamera):
    """A camera whose frames are given arrays (what a sensor would hand over)."""

    def __init__(self, frames: list[Frame], **kwargs) -> None:
        super().__init__(**kwargs)
        self.frames = list(frames)

    def grab(self) -> Frame:
        return self.frames[self.count]


def test_unproject_plane_comes_back_at_its_pose_within_1mm():
    pose = camera_pose()
    n = rot("x", 7) @ np.array([0.0, 0.0, 1.0])  # slightly tilted table
    offset = -0.015
    depth = render_plane(pose, n, offset)
    pts, valid = unproject_depth(depth * 0.001, K.fx, K.fy, K.cx, K.cy, pose)
    assert valid.sum() == pts.shape[0] > 0.9 * H * W
    dist = pts @ n + offset
    assert np.abs(dist).max() < 1e-3
    # the plane fitted to the unprojected points is the true plane (normal and offset)
    c = pts.mean(axis=0)
    fit_n = np.linalg.svd(pts - c, full_matrices=False)[2][-1]
    fit_n *= np.sign(fit_n @ n)
    assert np.degrees(np.arccos(min(1.0, fit_n @ n))) < 0.1
    assert abs(-(fit_n @ c) - offset) < 1e-3
    # the principal ray lands where the camera looks: pixel (cx, cy) of the depth image
    u0, v0 = int(round(K.cx)), int(round(K.cy))
    p0 = pts[np.flatnonzero(valid.ravel()) == v0 * W + u0][0]
    ray = pose[:3, :3] @ np.array([0, 0, 1.0])
    s = -(n @ pose[:3, 3] + offset) / (n @ ray)
    assert np.linalg.norm(p0 - (pose[:3, 3] + s * ray)) < 3e-3


def test_unproject_identity_matches_pinhole_and_depth_limits():
    depth = np.zeros((4, 5))
    depth[2, 3] = 0.5
    depth[1, 1] = 3.0  # beyond max_depth
    depth[0, 0] = np.nan
    pts, valid = unproject_depth(depth, 100.0, 200.0, 2.0, 1.0, None, max_depth=2.0)
    assert valid.sum() == 1
    np.testing.assert_allclose(pts[0], [(3 - 2) * 0.5 / 100, (2 - 1) * 0.5 / 200, 0.5])
    with pytest.raises(ValueError, match="extrinsic"):
        unproject_depth(depth, 1, 1, 0, 0, np.ones((4, 4)))
    with pytest.raises(ValueError, match="2-D"):
        unproject_depth(np.zeros(5), 1, 1, 0, 0)


def scene_frames(pose: np.ndarray, n_frames: int = 2) -> list[Frame]:
    table = render_plane(pose, np.array([0.0, 0.0, 1.0]), 0.0)
    frames = []
    for k in range(n_frames):
        d = table.copy()
        box = np.zeros_like(d, dtype=bool)
        box[90 + 5 * k : 150, 120:200] = True
        d[box] = np.maximum(d[box].astype(np.int64) - 40, 1).astype(np.uint16)  # 4 cm closer
        color = np.full((H, W, 3), 200, np.uint8)
        color[box] = (200, 40, 40)
        frames.append(Frame(d, 0.001, K, color, float(k)))
    return frames


def test_camera_segments_the_object_in_the_robot_frame():
    pose = camera_pose()
    cam = SyntheticCamera(
        scene_frames(pose, 1),
        calibration=Calibration(pose),
        segmentation=SegmentationConfig(cluster_eps=0.02),
    )
    assert isinstance(cam, Camera)
    obj = cam.object_cloud()
    assert obj.shape[0] > 500
    # the object is above the table (z = 0 in the robot frame), the table is gone
    assert obj[:, 2].min() > 0.004
    assert cam.last_segmentation["plane"] is not None


def test_recorded_frames_round_trip(tmp_path):
    pose = camera_pose()
    frames = scene_frames(pose, 3)
    seg = SegmentationConfig(cluster_eps=0.02)
    live = SyntheticCamera(frames, calibration=Calibration(pose), segmentation=seg, record=tmp_path)
    live_clouds = [live.object_cloud() for _ in frames]
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"frame_000{i}.npz" for i in range(3)]
    # replay: the extrinsic stored with each frame is used, no calibration needed
    replay = RecordedCamera(tmp_path, segmentation=seg)
    assert len(replay) == 3
    for cloud in live_clouds:
        np.testing.assert_array_equal(replay.object_cloud(), cloud)
    with pytest.raises(RuntimeError, match="all 3 frames have been replayed"):
        replay.object_cloud()
    f0 = Frame.load(tmp_path / "frame_0000.npz")
    np.testing.assert_array_equal(f0.depth, frames[0].depth)
    np.testing.assert_array_equal(f0.color, frames[0].color)
    assert f0.depth.dtype == np.uint16 and f0.intrinsics == K
    # a different calibration overrides the recorded extrinsic
    shifted = pose.copy()
    shifted[:3, 3] += [0.1, 0.0, 0.0]
    moved = RecordedCamera(tmp_path, calibration=Calibration(shifted))
    raw = RecordedCamera(tmp_path)
    np.testing.assert_allclose(moved.object_cloud(), raw.object_cloud() + [0.1, 0.0, 0.0])
    # via the factory, as `servo --camera recorded --sensor.recording DIR` does
    cam = make_camera("recorded", SensorConfig(recording=tmp_path), None, seg)
    np.testing.assert_array_equal(cam.object_cloud(), live_clouds[0])


def test_recorded_camera_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such folder"):
        RecordedCamera(tmp_path / "missing")
    with pytest.raises(ValueError, match="no frame_"):
        RecordedCamera(tmp_path)
    (tmp_path / "frame_0000.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a recorded camera frame"):
        RecordedCamera(tmp_path).object_cloud()
    with pytest.raises(ValueError, match="needs --sensor.recording"):
        make_camera("recorded", SensorConfig(), None, None)
    with pytest.raises(ValueError, match="needs --calibration"):
        make_camera("kinect", SensorConfig(), None, None)


@pytest.mark.skipif(importlib.util.find_spec("pyk4a") is not None, reason="pyk4a is installed")
def test_missing_extra_says_which_extra_to_install():
    with pytest.raises(RuntimeError, match=r"pip install 'deformernet\[kinect\]'"):
        require_extra("pyk4a", "kinect")
    with pytest.raises(RuntimeError, match=r"deformernet\[kinect\]"):
        make_camera("kinect", SensorConfig(), Calibration(), None)


def _device_or_skip(module: str, count) -> object:
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not installed")
    try:
        mod = importlib.import_module(module)
        n = count(mod)
    except Exception as exc:  # the SDK library itself may be missing
        pytest.skip(f"{module} unusable here: {exc}")
    if n == 0:
        pytest.skip(f"no {module} device attached")
    return mod


@pytest.mark.hardware
def test_kinect_frame_hardware():
    _device_or_skip("pyk4a", lambda m: m.connected_device_count())
    cam = make_camera("kinect", SensorConfig(), Calibration(), None)
    try:
        cloud = cam.scene_cloud()
    finally:
        cam.close()
    assert cloud.points.shape[0] > 1000 and cloud.colors is not None


@pytest.mark.hardware
def test_realsense_frame_hardware():
    _device_or_skip("pyrealsense2", lambda m: len(m.context().query_devices()))
    cam = make_camera("realsense", SensorConfig(), Calibration(), None)
    try:
        cloud = cam.scene_cloud()
    finally:
        cam.close()
    assert cloud.points.shape[0] > 1000 and cloud.colors is not None


# -- the vendor glue, with stand-in modules (the real ones are tested by the hardware tests) ------
class _Enum:
    def __getattr__(self, name):
        return name


class FakeK4A:
    """What KinectCamera uses of pyk4a 1.5.0: PyK4A, Config, enums, captures, calibration."""

    ColorResolution = DepthMode = CalibrationType = _Enum()

    def __init__(self, depth_mm: np.ndarray, bgra: np.ndarray) -> None:
        self.depth_mm, self.bgra, self.started, self.stopped = depth_mm, bgra, False, False

    def connected_device_count(self) -> int:
        return 1

    def Config(self, **kw):  # noqa: N802 (pyk4a's name)
        self.config = kw
        return kw

    def PyK4A(self, config, device_id=0):  # noqa: N802
        outer = self

        class Device:
            calibration = type(
                "Cal",
                (),
                {
                    "get_camera_matrix": lambda self, kind: np.array(
                        [[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]]
                    )
                },
            )()

            def start(self):
                outer.started = True

            def stop(self):
                outer.stopped = True

            def get_capture(self, timeout):
                return type("Cap", (), {"transformed_depth": outer.depth_mm, "color": outer.bgra})()

        return Device()


def test_kinect_glue_with_a_stand_in_module(monkeypatch):
    import sys

    pose = camera_pose()
    frame = scene_frames(pose, 1)[0]
    bgra = np.concatenate([frame.color[..., ::-1], np.full((H, W, 1), 255, np.uint8)], axis=-1)
    fake = FakeK4A(frame.depth, bgra)
    monkeypatch.setitem(sys.modules, "pyk4a", fake)
    cam = make_camera(
        "kinect", SensorConfig(), Calibration(pose), SegmentationConfig(cluster_eps=0.02)
    )
    assert fake.started and fake.config["depth_mode"] == "NFOV_UNBINNED"
    assert fake.config["color_resolution"] == "RES_720P"
    assert cam.intrinsics == K
    ref = SyntheticCamera(
        [frame], calibration=Calibration(pose), segmentation=SegmentationConfig(cluster_eps=0.02)
    )
    np.testing.assert_array_equal(cam.object_cloud(), ref.object_cloud())
    np.testing.assert_array_equal(cam.last_frame.color, frame.color)  # BGRA -> RGB
    cam.close()
    assert fake.stopped
    with pytest.raises(ValueError, match="depth_mode"):
        make_camera("kinect", SensorConfig(depth_mode="bad"), Calibration(pose), None)


class FakeRealSense:
    """What RealSenseCamera uses of pyrealsense2: pipeline, config, align, frames, intrinsics."""

    stream = format = _Enum()

    def __init__(self, depth: np.ndarray, scale: float, rgb: np.ndarray) -> None:
        self.depth, self.scale, self.rgb = depth, scale, rgb
        self.enabled: list = []
        self.stopped = False

    def context(self):
        return type("Ctx", (), {"query_devices": lambda self: [object()]})()

    def config(self):
        outer = self

        class Config:
            def enable_device(self, serial):
                outer.enabled.append(("device", serial))

            def enable_stream(self, *args):
                outer.enabled.append(args)

        return Config()

    def align(self, to):
        return type("Align", (), {"process": lambda self, frames: frames})()

    def pipeline(self):
        outer = self
        k = type("K", (), {"fx": K.fx, "fy": K.fy, "ppx": K.cx, "ppy": K.cy})()

        class Data:
            def __init__(self, a):
                self.a = a

            def get_data(self):
                return self.a

        class Frames:
            def get_depth_frame(self):
                return Data(outer.depth)

            def get_color_frame(self):
                return Data(outer.rgb)

        class Profile:
            def get_device(self):
                sensor = type("S", (), {"get_depth_scale": lambda self: outer.scale})()
                return type("D", (), {"first_depth_sensor": lambda self: sensor})()

            def get_stream(self, kind):
                vsp = type("V", (), {"get_intrinsics": lambda self: k})()
                return type("P", (), {"as_video_stream_profile": lambda self: vsp})()

        class Pipeline:
            def start(self, config):
                return Profile()

            def wait_for_frames(self, timeout_ms):
                return Frames()

            def stop(self):
                outer.stopped = True

        return Pipeline()


def test_realsense_glue_with_a_stand_in_module(monkeypatch):
    import sys

    pose = camera_pose()
    frame = scene_frames(pose, 1)[0]
    # a D405-like sensor: 0.1 mm depth units
    depth = (frame.depth.astype(np.float64) * 10).astype(np.uint16)
    fake = FakeRealSense(depth, 0.0001, frame.color)
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake)
    seg = SegmentationConfig(cluster_eps=0.02)
    cam = make_camera("realsense", SensorConfig(serial="123"), Calibration(pose), seg)
    assert ("device", "123") in fake.enabled and ("depth", 640, 480, "z16", 30) in fake.enabled
    ref = SyntheticCamera([frame], calibration=Calibration(pose), segmentation=seg)
    np.testing.assert_allclose(cam.object_cloud(), ref.object_cloud(), atol=1e-9)
    cam.close()
    assert fake.stopped
