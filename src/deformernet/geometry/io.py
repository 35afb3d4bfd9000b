"""Point clouds from files and sensors: PLY, PCD, NPZ, ROS bags (PointCloud2) and depth PNGs.

Real data arrives in many containers; every reader here returns the same `CloudData` (points in
metres, optional colours in [0, 1]) and fails with a `FileNotFoundError` or `ValueError` that
names the file and says what is wrong, instead of handing a silently empty or partly garbage
cloud to the loop. Structure is checked, not only values: PLY is parsed by `plyfile` (x/y/z
properties, element count against the body), PCD by our own parser (header consistency, body
size), NPZ members must be numeric arrays (docs/inputs.md).

    from deformernet.geometry.io import read_cloud, write_cloud
    data = read_cloud("scene.ply")                 # .ply .pcd .npz .bag, or a rosbag2 folder
    write_cloud("goal.npz", data.points, data.colors)

ROS bags are read with `rosbags` (pure Python, no ROS install), ROS 1 (`.bag`) and ROS 2 (a
folder with `metadata.yaml`, sqlite3 or mcap storage); `sensor_msgs/PointCloud2` is decoded
here from its `fields`, `point_step`, `row_step` and `data`.
"""

from __future__ import annotations

import io
import os
import re
import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import lzf
import numpy as np
import plyfile

PathLike = str | os.PathLike[str]

CLOUD_SUFFIXES = (".ply", ".pcd", ".npz")
"""Formats `write_cloud` writes and `read_cloud` reads directly (plus ROS bags and folders)."""

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"

MAX_ABS_COORDINATE = 1.0e6
"""Coordinates beyond this (metres, 1000 km) are refused: no sensor produces them, and they
overflow the float32 the model uses; a file in wrong units or garbage is the usual cause."""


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
    big = float(np.abs(pts).max())
    if big > MAX_ABS_COORDINATE:
        raise ValueError(
            f"{source}: a coordinate is {big:.3g} m, beyond {MAX_ABS_COORDINATE:.0e} m; points "
            "must be in metres (wrong units or a corrupt file?)"
        )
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


# -- PLY (plyfile) / PCD (own parser) ------------------------------------------------------------
def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, not a cloud file") from None


def _xyz_colors(fields: dict[str, np.ndarray], source: str) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) points from x/y/z columns and colours from red/green/blue (or r/g/b) if present."""
    pts = np.stack([np.asarray(fields[k], dtype=np.float64) for k in "xyz"], axis=1)
    for names in (
        ("red", "green", "blue"),
        ("r", "g", "b"),
        ("diffuse_red", "diffuse_green", "diffuse_blue"),
    ):
        if all(n in fields for n in names):
            cols = np.stack([np.asarray(fields[n]) for n in names], axis=1)
            if np.issubdtype(cols.dtype, np.integer) and cols.dtype != np.uint8:
                if cols.min(initial=0) < 0 or cols.max(initial=0) > 255:
                    raise ValueError(f"{source}: colour values outside 0..255")
                cols = cols.astype(np.uint8)
            return pts, cols
    return pts, None


def read_ply(path: PathLike) -> CloudData:
    """PLY (ascii or binary) vertices via `plyfile`, with colours when the file has them.

    Checked: the header parses, `element vertex` has float-or-int x, y and z properties, and the
    body holds exactly the rows the header declares (no fewer, no trailing data).
    """
    p = _existing(path)
    raw = _read_bytes(p)
    if not raw.startswith(b"ply"):
        raise ValueError(f"{p}: not a PLY file (it must start with 'ply', got {raw[:16]!r})")
    end = re.search(rb"end_header\r?\n", raw[:65536])
    if end is None:
        raise ValueError(f"{p}: malformed PLY header (no 'end_header' line)")
    stream = io.BytesIO(raw)
    try:
        ply = plyfile.PlyData.read(stream, mmap=False)
    except plyfile.PlyHeaderParseError as exc:
        raise ValueError(f"{p}: malformed PLY header ({exc})") from None
    except plyfile.PlyElementParseError as exc:
        raise ValueError(f"{p}: malformed or truncated PLY body ({exc})") from None
    except (
        plyfile.PlyParseError,
        ValueError,
        TypeError,
        IndexError,
        OverflowError,
        UnicodeDecodeError,
        MemoryError,
    ) as exc:
        raise ValueError(f"{p}: not a readable PLY file ({type(exc).__name__}: {exc})") from None
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise ValueError(f"{p}: PLY file has no 'element vertex' (elements: {names})")
    vertex = ply["vertex"]
    props = {q.name: q for q in vertex.properties}
    missing = [k for k in "xyz" if k not in props]
    if missing:
        raise ValueError(
            f"{p}: PLY vertex has no {'/'.join(missing)} property (properties: {list(props)})"
        )
    for k in "xyz":
        if isinstance(props[k], plyfile.PlyListProperty):
            raise ValueError(f"{p}: PLY vertex property {k!r} is a list, not a number")
    if ply.text:
        body = raw[end.end() :]
        rows = sum(1 for line in body.splitlines() if line.strip())
        declared = sum(int(e.count) for e in ply.elements)
        if rows != declared:
            raise ValueError(
                f"{p}: PLY body has {rows} data lines, the header declares {declared} rows"
            )
    elif stream.tell() != len(raw):
        raise ValueError(
            f"{p}: PLY body has {len(raw) - stream.tell()} bytes after the "
            f"{int(vertex.count)} vertices the header declares (wrong count or junk)"
        )
    data = vertex.data
    pts, cols = _xyz_colors({n: data[n] for n in data.dtype.names}, str(p))
    return _finish(pts, cols, str(p))


_PCD_TYPES = {
    ("F", 4): "f4",
    ("F", 8): "f8",
    ("U", 1): "u1",
    ("U", 2): "u2",
    ("U", 4): "u4",
    ("U", 8): "u8",
    ("I", 1): "i1",
    ("I", 2): "i2",
    ("I", 4): "i4",
    ("I", 8): "i8",
}


def _pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """Header entries and the offset of the body; any malformation raises ValueError."""
    head: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0 or pos > 65536:
            missing = [k for k in ("FIELDS", "POINTS", "DATA") if k not in head]
            raise ValueError(f"{path}: not a PCD file (header has no {missing[0]} line)")
        line = raw[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        head[tok[0].upper()] = tok[1:]
        if tok[0].upper() == "DATA":
            break
    for key in ("FIELDS", "POINTS"):
        if key not in head:
            raise ValueError(f"{path}: not a PCD file (header has no {key} line)")
    return head, pos


def _pcd_int(path: Path, head: dict[str, list[str]], key: str, default: int | None = None) -> int:
    vals = head.get(key)
    if vals is None and default is not None:
        return default
    try:
        v = int(vals[0])
    except (TypeError, IndexError, ValueError):
        raise ValueError(f"{path}: malformed PCD header ({key} {vals})") from None
    if v < 0:
        raise ValueError(f"{path}: malformed PCD header ({key} {v} is negative)")
    return v


def read_pcd(path: PathLike) -> CloudData:
    """PCL's PCD (ascii, binary or binary_compressed); NaN points (no return) are dropped.

    Checked: FIELDS has x y z, SIZE/TYPE/COUNT agree with FIELDS, POINTS = WIDTH x HEIGHT, and
    the body holds exactly POINTS rows (ascii lines or binary bytes).
    """
    p = _existing(path)
    raw = _read_bytes(p)
    head, body_at = _pcd_header(p, raw)
    names = head["FIELDS"]
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"{p}: PCD has no x y z fields (FIELDS {' '.join(names)})")
    if len(set(names)) != len(names):
        raise ValueError(f"{p}: PCD FIELDS repeats a name ({' '.join(names)})")
    nf = len(names)
    sizes = head.get("SIZE", ["4"] * nf)
    types = head.get("TYPE", ["F"] * nf)
    counts = head.get("COUNT", ["1"] * nf)
    if not (len(sizes) == len(types) == len(counts) == nf):
        raise ValueError(f"{p}: malformed PCD header (FIELDS, SIZE, TYPE, COUNT differ in length)")
    dtypes = []
    for n, s, t, c in zip(names, sizes, types, counts, strict=True):
        try:
            code = _PCD_TYPES[(t.upper(), int(s))]
            cnt = int(c)
        except (KeyError, ValueError):
            raise ValueError(f"{p}: malformed PCD header (field {n}: TYPE {t} SIZE {s})") from None
        if cnt < 1 or (n in "xyz" and cnt != 1):
            raise ValueError(f"{p}: malformed PCD header (field {n}: COUNT {c})")
        dtypes.append((n, "<" + code, (cnt,)) if cnt > 1 else (n, "<" + code))
    dt = np.dtype(dtypes)
    n_points = _pcd_int(p, head, "POINTS")
    width = _pcd_int(p, head, "WIDTH", n_points)
    height = _pcd_int(p, head, "HEIGHT", 1)
    if width * height != n_points:
        raise ValueError(f"{p}: PCD header says POINTS {n_points}, WIDTH x HEIGHT {width * height}")
    kind = (head.get("DATA") or [""])[0].lower()
    body = raw[body_at:]
    if kind == "ascii":
        lines = [ln for ln in body.splitlines() if ln.strip()]
        if len(lines) != n_points:
            raise ValueError(
                f"{p}: malformed or truncated PCD (header declares {n_points} points, the body "
                f"has {len(lines)} lines)"
            )
        ncol = sum(int(c) for c in counts)
        try:
            table = np.array([ln.split() for ln in lines], dtype=np.float64).reshape(-1, ncol)
        except ValueError:
            raise ValueError(
                f"{p}: malformed PCD body (a line that is not {ncol} numbers)"
            ) from None
        rec = np.zeros(n_points, dtype=dt)
        col = 0
        for n, c in zip(names, counts, strict=True):
            vals = table[:, col : col + int(c)]
            col += int(c)
            if n in ("rgb", "rgba"):  # packed 0x00RRGGBB, written as a float or an integer
                vals = _pcd_packed_ascii(vals[:, 0], dt[n], p)
            rec[n] = vals.reshape(rec[n].shape)
    elif kind == "binary":
        need = n_points * dt.itemsize
        if len(body) != need:
            raise ValueError(
                f"{p}: malformed or truncated PCD (binary body has {len(body)} bytes, "
                f"{n_points} points need {need})"
            )
        rec = np.frombuffer(body, dtype=dt, count=n_points)
    elif kind == "binary_compressed":
        rec = _pcd_compressed(p, body, dt, names, n_points)
    else:
        raise ValueError(f"{p}: PCD DATA {kind!r} unknown (ascii, binary, binary_compressed)")
    fields = {n: rec[n] for n in names}
    cols = None
    ckey = next((k for k in ("rgb", "rgba") if k in fields), None)
    if ckey is not None:
        packed = np.ascontiguousarray(fields[ckey]).reshape(-1)
        packed = packed.view(np.uint32) if packed.dtype.itemsize == 4 else packed.astype(np.uint32)
        cols = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1)
        cols = cols.astype(np.uint8)
    pts, _ = _xyz_colors(fields, str(p))
    return _finish(pts, cols, str(p))


def _pcd_packed_ascii(vals: np.ndarray, dtype: np.dtype, path: Path) -> np.ndarray:
    if dtype.kind == "f":  # PCL writes the float whose bits are the packed colour
        return vals.astype(np.float32)
    if not np.isfinite(vals).all() or (vals < 0).any() or (vals > 2**32 - 1).any():
        raise ValueError(f"{path}: PCD rgb values outside an unsigned 32-bit range")
    return vals.astype(dtype)


def _lzf_decompress(src: bytes, size: int, path: Path) -> bytes:
    """LZF (liblzf, through python-neo-lzf) as PCL's binary_compressed uses; exact size."""
    try:
        out = lzf.decompress(src, size)
    except ValueError:
        out = None
    if out is None or len(out) != size:
        got = "more than declared" if out is None else f"{len(out)} bytes"
        raise ValueError(f"{path}: corrupt PCD compressed body ({got}, not {size})")
    return bytes(out)


def _pcd_compressed(path: Path, body: bytes, dt: np.dtype, names: list[str], n: int) -> np.ndarray:
    if len(body) < 8:
        raise ValueError(f"{path}: truncated PCD (binary_compressed body under 8 bytes)")
    csize, usize = (int(v) for v in np.frombuffer(body[:8], dtype="<u4"))
    if usize != n * dt.itemsize:
        raise ValueError(
            f"{path}: malformed PCD (uncompressed size {usize}, {n} points need {n * dt.itemsize})"
        )
    if len(body) - 8 < csize:
        raise ValueError(f"{path}: truncated PCD (compressed body {len(body) - 8} < {csize} bytes)")
    flat = _lzf_decompress(body[8 : 8 + csize], usize, path) if usize else b""
    rec = np.zeros(n, dtype=dt)
    off = 0
    for name in names:  # stored field by field (structure of arrays)
        ft = dt[name]
        ln = n * ft.itemsize
        rec[name] = np.frombuffer(
            flat[off : off + ln], dtype=ft.base, count=n * max(1, ft.itemsize // ft.base.itemsize)
        ).reshape(rec[name].shape)
        off += ln
    return rec


# -- NPZ ------------------------------------------------------------------------------------------
def read_npz(path: PathLike) -> CloudData:
    """NumPy archive with `points` (N, 3) and optional `colors` (N, 3); pickles are refused."""
    p = _existing(path)
    if p.is_dir():
        raise ValueError(f"{p}: is a folder, not a cloud file")
    with open(p, "rb") as f:
        head = f.read(6)
    if not head.startswith(b"PK"):
        what = "a single .npy array" if head.startswith(b"\x93NUMPY") else f"it starts {head!r}"
        raise ValueError(f"{p}: not an NPZ archive (a zip file starting 'PK'; {what})")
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
    for name, arr in (("points", points), ("colors", colors)):
        if arr is not None and not isinstance(arr, np.ndarray):  # a member that is not .npy
            raise ValueError(f"{p}: NPZ member {name!r} is not a NumPy array")
        if arr is not None and arr.dtype.kind not in "fiu":
            raise ValueError(f"{p}: NPZ {name!r} must hold numbers, not dtype {arr.dtype}")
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
        img = iio.imread(p, plugin="pillow")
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
            mask = iio.imread(mp, plugin="pillow")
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
    with _overflow_is_an_error(p):
        return _read_any(p, topic, index, intrinsics, depth_scale)


@contextmanager
def _overflow_is_an_error(p: Path) -> Iterator[None]:
    """A numeric warning while decoding (1e40 cast to a float32 property) is the file's error,
    said in one line, not a library warning followed by 'NaN or infinite'."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        try:
            yield
        except RuntimeWarning as exc:
            raise ValueError(
                f"{p}: a value does not fit the file's number type ({exc}); points must be in "
                "metres (wrong units or a corrupt file?)"
            ) from None


def _read_any(
    p: Path, topic: str | None, index: int, intrinsics: Intrinsics | None, depth_scale: float
) -> CloudData:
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


def _write_ply(path: str, pts: np.ndarray, cols: np.ndarray | None) -> None:
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if cols is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.zeros(len(pts), dtype=fields)
    for i, k in enumerate("xyz"):
        rec[k] = pts[:, i]
    if cols is not None:
        c8 = np.clip(np.rint(cols * 255.0), 0, 255).astype(np.uint8)
        rec["red"], rec["green"], rec["blue"] = c8[:, 0], c8[:, 1], c8[:, 2]
    plyfile.PlyData([plyfile.PlyElement.describe(rec, "vertex")], text=False).write(path)


def _write_pcd(path: str, pts: np.ndarray, cols: np.ndarray | None) -> None:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if cols is not None:
        fields.append(("rgb", "<u4"))
    rec = np.zeros(len(pts), dtype=fields)
    for i, k in enumerate("xyz"):
        rec[k] = pts[:, i]
    if cols is not None:
        c8 = np.clip(np.rint(cols * 255.0), 0, 255).astype(np.uint32)
        rec["rgb"] = (c8[:, 0] << 16) | (c8[:, 1] << 8) | c8[:, 2]
    names = " ".join(n for n, _ in fields)
    k = len(fields)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {names}\nSIZE {' '.join(['4'] * k)}\n"
        f"TYPE {' '.join(['F'] * 3 + (['U'] if cols is not None else []))}\n"
        f"COUNT {' '.join(['1'] * k)}\nWIDTH {len(pts)}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA binary\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


def write_cloud(path: PathLike, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write .ply (binary, plyfile) / .pcd (binary) or .npz (`points`, `colors`), atomically.

    The file gets the usual permissions of a new file (0666 less the umask), not a temp file's.
    """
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
        elif suffix == ".ply":
            _write_ply(tmp, pts, cols)
        else:
            _write_pcd(tmp, pts, cols)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def _umask() -> int:
    """The process umask (from /proc on Linux; elsewhere read by setting and restoring it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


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
