"""Point clouds from files and sensors: PLY, PCD, NPZ, ROS bags (PointCloud2) and depth PNGs.

Real data arrives in many containers; every reader here returns the same `CloudData` (points in
metres, optional colours in [0, 1]) and fails with a `FileNotFoundError` or `ValueError` that
names the file and says what is wrong, instead of handing a silently empty cloud to the loop
(open3d alone returns an empty or partly garbage cloud on a malformed file).

    from deformernet.geometry.io import read_cloud, write_cloud
    data = read_cloud("scene.ply")                 # .ply .pcd .npz .bag, or a rosbag2 folder
    write_cloud("goal.npz", data.points, data.colors)

ROS bags are read with `rosbags` (pure Python, no ROS install), ROS 1 (`.bag`) and ROS 2 (a
folder with `metadata.yaml`, sqlite3 or mcap storage); `sensor_msgs/PointCloud2` is decoded
here from its `fields`, `point_step`, `row_step` and `data`.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PathLike = str | os.PathLike[str]

CLOUD_SUFFIXES = (".ply", ".pcd", ".npz")
"""Formats `write_cloud` writes and `read_cloud` reads directly (plus ROS bags and folders)."""

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


@dataclass
class CloudData:
    """A cloud read from a file: (N, 3) float64 points and optional (N, 3) colours in [0, 1]."""

    points: np.ndarray
    colors: np.ndarray | None = None
    source: str = ""
    """Where the cloud came from (file, and topic/index for bags), for messages and logs."""
    dropped_invalid: int = 0
    """Points removed because a coordinate was NaN or infinite (sensors mark missing returns so)."""

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera intrinsics in pixels (x to the right, y down, z forward: OpenCV/ROS)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def validate(self) -> Intrinsics:
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"intrinsics: {name} = {v} is not finite")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics: fx, fy must be positive, got {self.fx}, {self.fy}")
        return self


# -- helpers -------------------------------------------------------------------------------------
def _existing(path: PathLike, what: str = "file") -> Path:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such {what}")
    return p


def _finish(points: np.ndarray, colors: np.ndarray | None, source: str) -> CloudData:
    """Drop non-finite points, check shapes, refuse empty clouds; all messages name `source`."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{source}: points must be (N, 3), got shape {pts.shape}")
    cols = None
    if colors is not None:
        cols = np.asarray(colors)
        if cols.shape != pts.shape:
            raise ValueError(
                f"{source}: colors must match the points' shape {pts.shape}, got {cols.shape}"
            )
        cols = _normalise_colors(cols, source)
    ok = np.isfinite(pts).all(axis=1)
    dropped = int((~ok).sum())
    if dropped:
        pts = pts[ok]
        cols = None if cols is None else cols[ok]
    if pts.shape[0] == 0:
        reason = f"all {dropped} points are NaN or infinite" if dropped else "it holds no points"
        raise ValueError(f"{source}: no usable points ({reason})")
    return CloudData(pts, cols, source, dropped)


def _normalise_colors(cols: np.ndarray, source: str) -> np.ndarray:
    """Colours as float64 in [0, 1]: integer types are scaled by their maximum (uint8 -> /255)."""
    if np.issubdtype(cols.dtype, np.integer):
        return cols.astype(np.float64) / float(np.iinfo(cols.dtype).max)
    c = cols.astype(np.float64)
    if not np.isfinite(c).all():
        raise ValueError(f"{source}: colors contain NaN or infinity")
    if c.size and c.max() > 1.0:
        if c.max() <= 255.0 and c.min() >= 0.0:
            return c / 255.0
        raise ValueError(f"{source}: colors must be in [0, 1] or [0, 255], max is {c.max():g}")
    if c.size and c.min() < 0.0:
        raise ValueError(f"{source}: colors must be non-negative, min is {c.min():g}")
    return c


# -- PLY / PCD (open3d, with our own header check) -----------------------------------------------
_PLY_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1,
    "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4,
    "float": 4, "float32": 4, "double": 8, "float64": 8,
}  # fmt: skip


def _ply_header(path: Path) -> tuple[str, int, int | None]:
    """(format, vertex count, expected file size or None) from a PLY header.

    open3d reads a truncated binary PLY without complaint (the tail is garbage), so the size a
    fixed-layout binary file must have is computed here and checked.
    """
    with open(path, "rb") as f:
        head = f.read(65536)
    if not head.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (it must start with 'ply', got {head[:16]!r})")
    end = re.search(rb"end_header\r?\n", head)
    if end is None:
        raise ValueError(f"{path}: malformed PLY header (no 'end_header' line)")
    lines = head[: end.start()].decode("ascii", errors="replace").splitlines()
    fmt, elements = "", []
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3:
            try:
                elements.append([tok[1], int(tok[2]), 0, False])
            except ValueError:
                raise ValueError(f"{path}: malformed PLY header line {line!r}") from None
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                elements[-1][3] = True
            elif tok[1] in _PLY_SIZES:
                elements[-1][2] += _PLY_SIZES[tok[1]]
            else:
                raise ValueError(f"{path}: unknown PLY property type in {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"{path}: malformed PLY header (format {fmt!r} unknown)")
    vertex = [e for e in elements if e[0] == "vertex"]
    if not vertex:
        raise ValueError(f"{path}: PLY file has no 'element vertex'")
    expected = None
    if fmt != "ascii" and not any(e[3] for e in elements):
        expected = end.end() + sum(e[1] * e[2] for e in elements)
    return fmt, int(vertex[0][1]), expected


def _pcd_points_declared(path: Path) -> int:
    with open(path, "rb") as f:
        head = f.read(4096)
    text = head.decode("ascii", errors="replace")
    fields = {ln.split()[0]: ln.split()[1:] for ln in text.splitlines() if ln and ln[0] != "#"}
    for key in ("FIELDS", "POINTS", "DATA"):
        if key not in fields:
            raise ValueError(f"{path}: not a PCD file (header has no {key} line)")
    if not {"x", "y", "z"} <= set(fields["FIELDS"]):
        raise ValueError(f"{path}: PCD has no x y z fields (FIELDS {' '.join(fields['FIELDS'])})")
    try:
        return int(fields["POINTS"][0])
    except (IndexError, ValueError):
        raise ValueError(f"{path}: malformed PCD header (POINTS {fields['POINTS']})") from None


def _read_open3d(path: Path, expected: int, kind: str) -> CloudData:
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pcd = o3d.io.read_point_cloud(
            str(path), format="auto", remove_nan_points=False, remove_infinite_points=False
        )
    n = len(pcd.points)
    if n != expected:
        raise ValueError(
            f"{path}: malformed or truncated {kind} (header declares {expected} points, "
            f"{n} could be read)"
        )
    colors = np.asarray(pcd.colors) if pcd.has_colors() else None
    return _finish(np.asarray(pcd.points), colors, str(path))


def read_ply(path: PathLike) -> CloudData:
    """PLY (ascii or binary) vertices, with colours when the file has them."""
    p = _existing(path)
    _, n, size = _ply_header(p)
    if size is not None and p.stat().st_size < size:
        raise ValueError(
            f"{p}: truncated PLY ({p.stat().st_size} bytes, the header's {n} vertices need {size})"
        )
    return _read_open3d(p, n, "PLY")


def read_pcd(path: PathLike) -> CloudData:
    """PCL's PCD (ascii, binary or binary_compressed); NaN points (no return) are dropped."""
    p = _existing(path)
    return _read_open3d(p, _pcd_points_declared(p), "PCD")


# -- NPZ ------------------------------------------------------------------------------------------
def read_npz(path: PathLike) -> CloudData:
    """NumPy archive with `points` (N, 3) and optional `colors` (N, 3); pickles are refused."""
    p = _existing(path)
    try:
        z = np.load(p, allow_pickle=False)
    except Exception as exc:  # zipfile.BadZipFile, EOFError, ValueError, OSError ...
        raise ValueError(f"{p}: not a readable NPZ archive ({type(exc).__name__}: {exc})") from exc
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"{p}: a single .npy array, not an NPZ archive with a 'points' key")
    with z:
        keys = list(z.keys())
        if "points" not in keys:
            raise ValueError(f"{p}: NPZ has no 'points' array (keys: {keys})")
        try:
            points = z["points"]
            colors = z["colors"] if "colors" in keys else None
        except Exception as exc:  # object (pickled) arrays, corrupt members
            raise ValueError(f"{p}: cannot read its arrays ({type(exc).__name__}: {exc})") from exc
    return _finish(points, colors, str(p))


# -- ROS PointCloud2 ------------------------------------------------------------------------------
_PF_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
"""sensor_msgs/PointField datatype constants -> numpy type codes."""


def decode_pointcloud2(msg: object, source: str = "PointCloud2") -> CloudData:
    """Points (and colours from an `rgb`/`rgba` field) of a PointCloud2 message.

    Works on any object with the message's attributes (`fields`, `point_step`, `row_step`,
    `height`, `width`, `is_bigendian`, `data`), such as `rosbags` or rclpy messages.
    """
    try:
        fields = {f.name: f for f in msg.fields}
        point_step, row_step = int(msg.point_step), int(msg.row_step)
        height, width = int(msg.height), int(msg.width)
        raw = msg.data
        if isinstance(raw, (bytes, bytearray, memoryview)):
            data = np.frombuffer(raw, dtype=np.uint8)
        else:
            data = np.ascontiguousarray(np.asarray(raw, dtype=np.uint8)).reshape(-1)
        big = bool(msg.is_bigendian)
    except AttributeError as exc:
        raise ValueError(f"{source}: not a PointCloud2 message ({exc})") from exc
    missing = [k for k in "xyz" if k not in fields]
    if missing:
        raise ValueError(
            f"{source}: PointCloud2 has no {'/'.join(missing)} field (fields: {sorted(fields)})"
        )
    order = ">" if big else "<"
    names, formats, offsets = [], [], []
    color_key = next((k for k in ("rgb", "rgba") if k in fields), None)
    for k in ("x", "y", "z", *([color_key] if color_key else [])):
        f = fields[k]
        code = _PF_TYPES.get(int(f.datatype))
        if code is None:
            raise ValueError(f"{source}: field {k!r} has unknown datatype {f.datatype}")
        if k == color_key:
            code = "u4" if code in ("f4", "u4", "i4") else code  # packed 0x00RRGGBB
        names.append(k)
        formats.append(order + code)
        offsets.append(int(f.offset))
    end = max(o + np.dtype(fm).itemsize for o, fm in zip(offsets, formats, strict=True))
    if point_step < end:
        raise ValueError(f"{source}: point_step {point_step} is smaller than the fields ({end})")
    if row_step < width * point_step:
        raise ValueError(f"{source}: row_step {row_step} < width {width} x point_step {point_step}")
    need = height * row_step
    if data.size < need:
        raise ValueError(
            f"{source}: data has {data.size} bytes, height {height} x row_step {row_step} = "
            f"{need} are needed (truncated message)"
        )
    rows = data[:need].reshape(height, row_step)[:, : width * point_step]
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    rec = np.ascontiguousarray(rows).reshape(-1).view(dt)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    colors = None
    if color_key is not None:
        packed = rec[color_key].astype(np.uint32)
        colors = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1)
        colors = colors.astype(np.uint8)
    return _finish(pts, colors, source)


def _open_bag(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    # Bags without embedded definitions (rosbag2 sqlite from older ROS 2) use the Humble types.
    store = get_typestore(Stores.ROS2_HUMBLE)
    if path.is_file() and path.suffix in (".db3", ".mcap"):
        path = path.parent
    return AnyReader([path], default_typestore=store)


def rosbag_topics(path: PathLike) -> dict[str, int]:
    """PointCloud2 topics in a bag and their message counts."""
    p = _existing(path, "bag")
    try:
        with _open_bag(p) as reader:
            return {
                c.topic: int(c.msgcount) for c in reader.connections if c.msgtype == POINTCLOUD2
            }
    except FileNotFoundError:
        raise
    except Exception as exc:  # rosbags raises its own error types for every malformation
        raise ValueError(f"{p}: not a readable ROS bag ({type(exc).__name__}: {exc})") from exc


def iter_rosbag_clouds(path: PathLike, topic: str | None = None) -> Iterator[tuple[int, CloudData]]:
    """(timestamp ns, cloud) for every PointCloud2 message on `topic` (the only one if None)."""
    p = _existing(path, "bag")
    try:
        reader = _open_bag(p)
        reader.open()
    except Exception as exc:
        raise ValueError(f"{p}: not a readable ROS bag ({type(exc).__name__}: {exc})") from exc
    try:
        conns = [c for c in reader.connections if c.msgtype == POINTCLOUD2]
        topics = sorted({c.topic for c in conns})
        if not topics:
            all_topics = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
            raise ValueError(f"{p}: no PointCloud2 topic in the bag (topics: {all_topics})")
        if topic is None:
            if len(topics) > 1:
                raise ValueError(f"{p}: several PointCloud2 topics {topics}; choose one (topic=)")
            topic = topics[0]
        if topic not in topics:
            raise ValueError(f"{p}: no PointCloud2 topic {topic!r} (PointCloud2 topics: {topics})")
        conns = [c for c in conns if c.topic == topic]
        for k, (conn, stamp, raw) in enumerate(reader.messages(connections=conns)):
            src = f"{p} [{topic} #{k}]"
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                raise ValueError(f"{src}: cannot decode the message ({exc})") from exc
            yield int(stamp), decode_pointcloud2(msg, src)
    except ValueError:
        raise
    except Exception as exc:
        raise ValueError(f"{p}: not a readable ROS bag ({type(exc).__name__}: {exc})") from exc
    finally:
        reader.close()


def read_rosbag_cloud(path: PathLike, topic: str | None = None, index: int = 0) -> CloudData:
    """Message number `index` (0 = first, -1 = last) of a PointCloud2 topic in a ROS 1/2 bag."""
    clouds = iter_rosbag_clouds(path, topic)
    if index < 0:
        items = list(clouds)
        if len(items) < -index:
            raise ValueError(f"{path}: index {index} but the topic has {len(items)} messages")
        return items[index][1]
    n = 0
    for _, cloud in clouds:
        if n == index:
            clouds.close()
            return cloud
        n += 1
    raise ValueError(f"{path}: index {index} but the topic has only {n} messages")


# -- depth images ---------------------------------------------------------------------------------
def depth_to_cloud(
    depth_m: np.ndarray,
    intrinsics: Intrinsics,
    mask: np.ndarray | None = None,
    min_depth: float = 1e-6,
) -> np.ndarray:
    """Unproject a depth image (metres; 0 = no return) into camera-frame points (N, 3)."""
    k = intrinsics.validate()
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth: expected a 2-D image, got shape {d.shape}")
    valid = np.isfinite(d) & (d > min_depth)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != d.shape:
            raise ValueError(f"mask: shape {m.shape} does not match the depth image {d.shape}")
        valid &= m
    v, u = np.nonzero(valid)
    z = d[v, u]
    return np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)


def read_depth_png(
    path: PathLike,
    intrinsics: Intrinsics,
    depth_scale: float = 0.001,
    mask: np.ndarray | PathLike | None = None,
) -> CloudData:
    """A 16-bit depth PNG (default millimetres: `depth_scale` metres per unit) -> camera cloud.

    `mask` (a boolean image or a PNG path, non-zero = keep) restricts it to the object.
    """
    import imageio.v3 as iio

    p = _existing(path)
    if not depth_scale > 0:
        raise ValueError(f"depth_scale: must be positive (metres per unit), got {depth_scale}")
    try:
        img = iio.imread(p)
    except Exception as exc:
        raise ValueError(f"{p}: not a readable image ({type(exc).__name__}: {exc})") from exc
    if img.ndim != 2:
        raise ValueError(f"{p}: a depth PNG has one channel, this image has shape {img.shape}")
    if img.dtype != np.uint16:
        raise ValueError(
            f"{p}: expected a 16-bit depth PNG, got {img.dtype} (an 8-bit image is not depth)"
        )
    if mask is not None and not isinstance(mask, np.ndarray):
        mp = _existing(mask)
        try:
            mask = iio.imread(mp)
        except Exception as exc:
            raise ValueError(f"{mp}: not a readable mask image ({exc})") from exc
        if mask.ndim == 3:
            mask = mask[..., 0]
        mask = mask > 0
    if mask is not None and np.asarray(mask).shape != img.shape:
        raise ValueError(f"{p}: mask shape {np.asarray(mask).shape} != depth shape {img.shape}")
    pts = depth_to_cloud(img.astype(np.float64) * depth_scale, intrinsics, mask)
    if pts.shape[0] == 0:
        raise ValueError(
            f"{p}: no valid depth pixel (all zero{' or masked' if mask is not None else ''})"
        )
    return _finish(pts, None, str(p))


# -- dispatch and writing ------------------------------------------------------------------------
def read_cloud(
    path: PathLike,
    *,
    topic: str | None = None,
    index: int = 0,
    intrinsics: Intrinsics | None = None,
    depth_scale: float = 0.001,
) -> CloudData:
    """Read any supported cloud by its name: .ply, .pcd, .npz, .bag (ROS 1), a rosbag2 folder
    (or its .db3/.mcap), .png (depth, needs `intrinsics`)."""
    p = _existing(path, "file or bag folder")
    suffix = p.suffix.lower()
    if p.is_dir() or suffix in (".bag", ".db3", ".mcap"):
        return read_rosbag_cloud(p, topic, index)
    if suffix == ".ply":
        return read_ply(p)
    if suffix == ".pcd":
        return read_pcd(p)
    if suffix == ".npz":
        return read_npz(p)
    if suffix == ".png":
        if intrinsics is None:
            raise ValueError(f"{p}: a depth PNG needs camera intrinsics (fx, fy, cx, cy)")
        return read_depth_png(p, intrinsics, depth_scale)
    raise ValueError(
        f"{p}: unknown cloud format {suffix!r} (use .ply, .pcd, .npz, .bag, a rosbag2 folder, "
        "or a depth .png with intrinsics)"
    )


def load_points(path: PathLike, **kwargs) -> np.ndarray:
    """Only the (N, 3) points of `read_cloud`, for callers that need nothing else."""
    return read_cloud(path, **kwargs).points


def write_cloud(path: PathLike, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write .ply / .pcd (binary, via open3d) or .npz (`points`, `colors`), atomically."""
    from deformernet.geometry.validation import check_cloud

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise ValueError(f"{p}: can write {', '.join(CLOUD_SUFFIXES)}, not {suffix!r}")
    pts = check_cloud(points, f"{p}: points", min_points=1)
    cols = None
    if colors is not None:
        cols = _normalise_colors(np.asarray(colors), str(p))
        if cols.shape != pts.shape:
            raise ValueError(f"{p}: colors shape {cols.shape} != points shape {pts.shape}")
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.stem}.", suffix=suffix)
    os.close(fd)
    try:
        if suffix == ".npz":
            arrays = {"points": pts.astype(np.float32) if pts.dtype == np.float32 else pts}
            if cols is not None:
                arrays["colors"] = cols.astype(np.float32)
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **arrays)
        else:
            import open3d as o3d

            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            if cols is not None:
                pcd.colors = o3d.utility.Vector3dVector(cols)
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
                ok = o3d.io.write_point_cloud(tmp, pcd, write_ascii=False, compressed=False)
            if not ok:
                raise ValueError(f"{p}: open3d could not write the file")
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


__all__ = [
    "CloudData",
    "Intrinsics",
    "decode_pointcloud2",
    "depth_to_cloud",
    "iter_rosbag_clouds",
    "load_points",
    "read_cloud",
    "read_depth_png",
    "read_npz",
    "read_pcd",
    "read_ply",
    "read_rosbag_cloud",
    "rosbag_topics",
    "write_cloud",
]
