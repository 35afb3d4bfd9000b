"""Depth cameras behind the `Camera` protocol: Azure Kinect, RealSense, and recorded frames.

Every camera grabs a `Frame` (depth + optional colour + pinhole intrinsics), unprojects it with
`unproject_depth` (the one place the pinhole maths lives) into the robot/world frame through the
calibration's `camera_to_robot`, and segments the object out of the scene with
`perception.segment_object`. With `record=FOLDER` every frame is written as
`FOLDER/frame_NNNN.npz`; `RecordedCamera(FOLDER)` replays such a folder, so an episode recorded
on the bench reruns anywhere without the hardware.

The vendor libraries are optional extras, imported only when a camera is opened:
`pip install 'deformernet[kinect]'` (pyk4a, needs the Azure Kinect SDK) and
`pip install 'deformernet[realsense]'` (pyrealsense2).
"""

from __future__ import annotations

import dataclasses
import importlib
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np

from deformernet.config import OUT_DIR, OUT_FILE, TIME_S, Range
from deformernet.geometry import fuse_clouds
from deformernet.geometry.io import CloudData, Intrinsics, depth_to_cloud
from deformernet.perception.segmentation import SegmentationConfig, segment_object
from deformernet.robots.calibration import Calibration, check_transform, transform_points

FRAME_PATTERN = "frame_*.npz"


def require_extra(module: str, extra: str) -> Any:
    """Import an optional vendor module or fail with one line naming the extra to install."""
    try:
        return importlib.import_module(module)
    except (ImportError, OSError) as exc:
        raise RuntimeError(
            f"{module} is not available ({exc}); install it with "
            f"`pip install 'deformernet[{extra}]'` (and the vendor SDK)"
        ) from exc


def unproject_depth(
    depth_m: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    extrinsic: np.ndarray | None = None,
    min_depth: float = 1e-6,
    max_depth: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth image (metres, 0 = no return) + pinhole intrinsics + 4x4 camera-to-world extrinsic
    -> (N, 3) world points and the (H, W) mask of the pixels they came from (row-major order)."""
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth: expected a 2-D image, got shape {d.shape}")
    valid = np.isfinite(d) & (d > min_depth) & (d < max_depth)
    pts = depth_to_cloud(d, Intrinsics(fx, fy, cx, cy), mask=valid)
    if extrinsic is not None:
        pts = transform_points(check_transform(extrinsic, "extrinsic"), pts)
    return pts, valid


def frame_segmentation(cfg: SegmentationConfig, calibration: Calibration) -> SegmentationConfig:
    """Clouds are in the robot frame: turn the table normal towards the real camera (or use the
    calibrated table's normal) unless the user set `up` or `viewpoint` explicitly."""
    cfg = cfg.validate()
    if cfg.up is not None or tuple(cfg.viewpoint) != (0.0, 0.0, 0.0):
        return cfg
    if calibration.table_plane is not None:
        return dataclasses.replace(cfg, up=tuple(float(v) for v in calibration.table_plane[:3]))
    return dataclasses.replace(cfg, viewpoint=tuple(calibration.camera_position.tolist()))


@dataclass
class Frame:
    """One depth (+ colour) image as the sensor gave it."""

    depth: np.ndarray
    """(H, W) depth in sensor units (uint16 for real sensors); metres = depth * depth_scale."""
    depth_scale: float
    intrinsics: Intrinsics
    """Of the image the depth is aligned to (the colour camera's when colour is given)."""
    color: np.ndarray | None = None
    """(H, W, 3) uint8 RGB aligned to the depth, or None."""
    timestamp: float = 0.0
    extrinsic: np.ndarray | None = None
    """The camera-to-world transform it was recorded with (recorded frames only)."""

    @property
    def depth_m(self) -> np.ndarray:
        return np.asarray(self.depth, dtype=np.float64) * self.depth_scale

    def save(self, path: Path, extrinsic: np.ndarray) -> Path:
        k = self.intrinsics
        arrays: dict[str, Any] = {
            "depth": self.depth,
            "depth_scale": np.float64(self.depth_scale),
            "intrinsics": np.array([k.fx, k.fy, k.cx, k.cy], dtype=np.float64),
            "extrinsic": np.asarray(extrinsic, dtype=np.float64),
            "timestamp": np.float64(self.timestamp),
        }
        if self.color is not None:
            arrays["color"] = self.color
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: Path) -> Frame:
        """A recorded frame, with the extrinsic it was recorded with."""
        try:
            with np.load(path) as z:
                k = z["intrinsics"]
                frame = cls(
                    depth=z["depth"],
                    depth_scale=float(z["depth_scale"]),
                    intrinsics=Intrinsics(*(float(v) for v in k)),
                    color=z["color"] if "color" in z.files else None,
                    timestamp=float(z["timestamp"]),
                    extrinsic=check_transform(z["extrinsic"], f"{path}: extrinsic"),
                )
        except (KeyError, ValueError, OSError) as exc:
            raise ValueError(f"{path}: not a recorded camera frame ({exc})") from exc
        return frame


class DepthCamera(ABC):
    """Shared body of the cameras: grab -> (record) -> unproject -> world frame -> segment.

    Subclasses implement `grab() -> Frame` (and `close()` when they hold a device).
    """

    def __init__(
        self,
        calibration: Calibration | None = None,
        segmentation: SegmentationConfig | None = None,
        min_depth: float = 0.1,
        max_depth: float = 2.0,
        record: Path | None = None,
    ) -> None:
        if not 0 <= min_depth < max_depth:
            raise ValueError(
                f"camera: need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}"
            )
        self.calibration = calibration or Calibration()
        self.segmentation = None if segmentation is None else segmentation.validate()
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.record = None if record is None else Path(record)
        self.count = 0
        self.last_segmentation: dict | None = None
        self.last_frame: Frame | None = None

    @property
    def extrinsic(self) -> np.ndarray:
        return self.calibration.camera_to_robot

    @abstractmethod
    def grab(self) -> Frame:
        """The next depth (+ colour) frame from the sensor."""

    def frame_extrinsic(self, frame: Frame) -> np.ndarray:
        return self.extrinsic

    def frame_cloud(self, frame: Frame) -> CloudData:
        k = frame.intrinsics.validate()
        pts, valid = unproject_depth(
            frame.depth_m,
            k.fx,
            k.fy,
            k.cx,
            k.cy,
            self.frame_extrinsic(frame),
            self.min_depth,
            self.max_depth,
        )
        if pts.shape[0] == 0:
            raise RuntimeError(
                f"camera: no depth pixel between {self.min_depth} and {self.max_depth} m"
            )
        colors = None
        if frame.color is not None:
            if frame.color.shape[:2] != valid.shape:
                raise ValueError(
                    f"camera: colour {frame.color.shape[:2]} and depth {valid.shape} not aligned"
                )
            colors = frame.color[valid][:, :3].astype(np.float64) / 255.0
        return CloudData(pts, colors, f"{type(self).__name__} frame {self.count}")

    def scene_cloud(self) -> CloudData:
        """The whole scene in the world frame (the frame is recorded first when asked)."""
        frame = self.grab()
        self.last_frame = frame
        if self.record is not None:
            frame.save(self.record / f"frame_{self.count:04d}.npz", self.frame_extrinsic(frame))
        cloud = self.frame_cloud(frame)
        self.count += 1
        return cloud

    def object_cloud(self) -> np.ndarray:
        scene = self.scene_cloud()
        if self.segmentation is None:
            return scene.points
        frame = Calibration(self.frame_extrinsic(self.last_frame), self.calibration.table_plane)
        seg = segment_object(
            scene.points, scene.colors, frame_segmentation(self.segmentation, frame)
        )
        self.last_segmentation = seg.summary()
        return seg.points

    def close(self) -> None:  # noqa: B027 - optional hook; devices override it
        """Release the device (nothing to do for recorded frames)."""


class FusedCamera:
    """Two (or more) calibrated cameras as one: each segments its own view in the world frame
    (its calibration), and `object_cloud` fuses the views before the policy samples them
    (`geometry.fuse_clouds`), so the same models serve one view or several."""

    def __init__(self, cameras: list[Any]) -> None:
        if len(cameras) < 2:
            raise ValueError(f"FusedCamera: needs at least two cameras, got {len(cameras)}")
        self.cameras = list(cameras)

    def object_cloud(self) -> np.ndarray:
        views = [cam.object_cloud() for cam in self.cameras]
        names = [f"camera {i} ({type(c).__name__})" for i, c in enumerate(self.cameras)]
        fused = fuse_clouds(views, names)
        if not len(fused):
            raise RuntimeError("FusedCamera: no camera sees the object")
        return fused

    def close(self) -> None:
        for cam in self.cameras:
            cam.close()


class RecordedCamera(DepthCamera):
    """Replays `frame_NNNN.npz` files written by any camera's `record=` folder, in order.

    The extrinsic recorded with each frame is used unless a calibration is given.
    """

    def __init__(self, folder: Path, loop: bool = False, **kwargs: Any) -> None:
        self.use_recorded_extrinsic = kwargs.get("calibration") is None
        super().__init__(**kwargs)
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"recording {self.folder}: no such folder")
        self.files = sorted(self.folder.glob(FRAME_PATTERN))
        if not self.files:
            raise ValueError(f"recording {self.folder}: no {FRAME_PATTERN} files")
        if self.record is not None and self.record.resolve() == self.folder.resolve():
            raise ValueError(f"recording {self.folder}: cannot record into the folder replayed")
        self.loop = bool(loop)
        self.index = 0

    def __len__(self) -> int:
        return len(self.files)

    def grab(self) -> Frame:
        if self.index >= len(self.files):
            if not self.loop:
                raise RuntimeError(
                    f"recording {self.folder}: all {len(self.files)} frames have been replayed"
                )
            self.index = 0
        frame = Frame.load(self.files[self.index])
        self.index += 1
        return frame

    def frame_extrinsic(self, frame: Frame) -> np.ndarray:
        if self.use_recorded_extrinsic and frame.extrinsic is not None:
            return frame.extrinsic
        return self.extrinsic


KINECT_COLOR = ("720P", "1080P", "1440P", "1536P", "2160P", "3072P")
KINECT_DEPTH = ("NFOV_2X2BINNED", "NFOV_UNBINNED", "WFOV_2X2BINNED", "WFOV_UNBINNED")


class KinectCamera(DepthCamera):
    """Azure Kinect through pyk4a: depth transformed into the colour camera, colour intrinsics."""

    def __init__(
        self,
        device: int = 0,
        color_resolution: str = "720P",
        depth_mode: str = "NFOV_UNBINNED",
        timeout_s: float = 2.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        if color_resolution not in KINECT_COLOR:
            raise ValueError(f"kinect color_resolution: {color_resolution!r} not in {KINECT_COLOR}")
        if depth_mode not in KINECT_DEPTH:
            raise ValueError(f"kinect depth_mode: {depth_mode!r} not in {KINECT_DEPTH}")
        pyk4a = require_extra("pyk4a", "kinect")
        if pyk4a.connected_device_count() <= device:
            raise RuntimeError(f"kinect: no Azure Kinect at device index {device}")
        self.timeout_ms = int(timeout_s * 1000)
        self.k4a = pyk4a.PyK4A(
            pyk4a.Config(
                color_resolution=getattr(pyk4a.ColorResolution, f"RES_{color_resolution}"),
                depth_mode=getattr(pyk4a.DepthMode, depth_mode),
                synchronized_images_only=True,
            ),
            device_id=device,
        )
        self.k4a.start()
        m = np.asarray(self.k4a.calibration.get_camera_matrix(pyk4a.CalibrationType.COLOR))
        self.intrinsics = Intrinsics(float(m[0, 0]), float(m[1, 1]), float(m[0, 2]), float(m[1, 2]))

    def grab(self) -> Frame:
        cap = self.k4a.get_capture(timeout=self.timeout_ms)
        depth, color = cap.transformed_depth, cap.color
        if depth is None or color is None:
            raise RuntimeError("kinect: the capture has no depth or colour image")
        return Frame(
            depth, 0.001, self.intrinsics, np.ascontiguousarray(color[..., 2::-1]), time.time()
        )

    def close(self) -> None:
        self.k4a.stop()


class RealSenseCamera(DepthCamera):
    """Intel RealSense through pyrealsense2: depth aligned to colour, the colour intrinsics."""

    def __init__(
        self,
        serial: str | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        timeout_s: float = 2.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        rs = require_extra("pyrealsense2", "realsense")
        if len(rs.context().query_devices()) == 0:
            raise RuntimeError("realsense: no RealSense camera connected")
        self.timeout_ms = int(timeout_s * 1000)
        self.pipeline = rs.pipeline()
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        profile = self.pipeline.start(config)
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self.align = rs.align(rs.stream.color)
        k = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics = Intrinsics(float(k.fx), float(k.fy), float(k.ppx), float(k.ppy))

    def grab(self) -> Frame:
        frames = self.align.process(self.pipeline.wait_for_frames(self.timeout_ms))
        depth, color = frames.get_depth_frame(), frames.get_color_frame()
        if not depth or not color:
            raise RuntimeError("realsense: the frame set has no depth or colour image")
        return Frame(
            np.asanyarray(depth.get_data()).copy(),
            self.depth_scale,
            self.intrinsics,
            np.asanyarray(color.get_data()).copy(),
            time.time(),
        )

    def close(self) -> None:
        self.pipeline.stop()


CameraName = Literal["kinect", "realsense", "recorded"]
BUILTIN_CAMERAS = ("kinect", "realsense", "recorded")


@dataclass
class SensorConfig:
    """The built-in cameras (`--camera kinect|realsense|recorded`)."""

    min_depth: Annotated[float, Range(ge=0, le=100)] = 0.1
    """Depth pixels nearer than this (m) are dropped."""
    max_depth: Annotated[float, Range(gt=0, le=100)] = 2.0
    """Depth pixels farther than this (m) are dropped."""
    record: Annotated[Path | None, OUT_DIR] = None
    """Write every frame the camera grabs to this folder (frame_NNNN.npz); replay it with
    `--camera recorded --sensor.recording FOLDER`."""
    recording: Path | None = None
    """Folder of recorded frames for `--camera recorded`."""
    device: Annotated[int, Range(ge=0, le=1024)] = 0
    """Azure Kinect device index."""
    color_resolution: str = "720P"
    """Azure Kinect colour resolution (720P ... 3072P)."""
    depth_mode: str = "NFOV_UNBINNED"
    """Azure Kinect depth mode."""
    serial: str | None = None
    """RealSense serial number (default: the first camera found)."""
    width: Annotated[int, Range(ge=8, le=16384)] = 640
    height: Annotated[int, Range(ge=8, le=16384)] = 480
    fps: Annotated[int, Range(ge=1, le=1000)] = 30
    timeout_s: Annotated[float, TIME_S] = 2.0
    """How long to wait for a frame."""


def make_camera(
    name: str,
    cfg: SensorConfig,
    calibration: Calibration | None,
    segmentation: SegmentationConfig | None,
) -> DepthCamera:
    """A built-in camera by name, with the calibration's extrinsic and the segmentation."""
    common = dict(
        calibration=calibration,
        segmentation=segmentation,
        min_depth=cfg.min_depth,
        max_depth=cfg.max_depth,
        record=cfg.record,
    )
    if name == "recorded":
        if cfg.recording is None:
            raise ValueError("camera: --camera recorded needs --sensor.recording FOLDER")
        return RecordedCamera(cfg.recording, **common)
    if calibration is None:
        raise ValueError(
            f"calibration: --camera {name} needs --calibration FILE (deformernet calibrate)"
        )
    if name == "kinect":
        return KinectCamera(
            cfg.device, cfg.color_resolution, cfg.depth_mode, cfg.timeout_s, **common
        )
    if name == "realsense":
        return RealSenseCamera(cfg.serial, cfg.width, cfg.height, cfg.fps, cfg.timeout_s, **common)
    raise ValueError(
        f"camera: unknown built-in camera {name!r}; choose {', '.join(BUILTIN_CAMERAS)}"
    )


@dataclass
class CaptureConfig:
    """Grab one scene cloud (robot frame, with colour) from a camera: a goal, or a table cloud."""

    camera: CameraName = "kinect"
    calibration: Path | None = None
    """Calibration JSON (`deformernet calibrate`); without it the cloud stays in the camera
    frame (what `calibrate --table-cloud` wants)."""
    out: Annotated[Path, OUT_FILE] = Path("goal.ply")
    """Cloud file (.ply .pcd .npz); segment it later with `servo --segment` like every
    observation, so goal and observations go through the same steps."""
    sensor: SensorConfig = dataclasses.field(default_factory=SensorConfig)


def capture(cfg: CaptureConfig) -> CloudData:
    from deformernet.geometry.io import write_cloud

    cal = None if cfg.calibration is None else Calibration.load(cfg.calibration)
    if cal is None and cfg.camera != "recorded":
        cal = Calibration()  # camera frame
    cam = make_camera(cfg.camera, cfg.sensor, cal, None)
    try:
        cloud = cam.scene_cloud()
    finally:
        cam.close()
    write_cloud(cfg.out, cloud.points, cloud.colors)
    return cloud


__all__ = [
    "BUILTIN_CAMERAS",
    "CaptureConfig",
    "DepthCamera",
    "Frame",
    "KinectCamera",
    "RealSenseCamera",
    "RecordedCamera",
    "SensorConfig",
    "capture",
    "frame_segmentation",
    "make_camera",
    "require_extra",
    "unproject_depth",
]
