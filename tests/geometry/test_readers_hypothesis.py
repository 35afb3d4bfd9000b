"""Property-based tests of the cloud readers and validators (hypothesis).

Every generated file is either read correctly (the points a reference computation expects) or
refused with the library's error (ValueError naming the file); no other exception, and never a
cloud of uninitialised or out-of-range values. Each reader runs at least 200 cases.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deformernet.geometry.io import (
    MAX_ABS_COORDINATE,
    CloudData,
    Intrinsics,
    read_depth_png,
    read_npz,
    read_pcd,
    read_ply,
)
from deformernet.geometry.validation import check_cloud, check_object_cloud

CASES = settings(
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    derandomize=True,
)
K = Intrinsics(300.0, 300.0, 8.0, 6.0)

coord = st.one_of(
    st.floats(-0.5, 0.5, allow_nan=False, width=32),
    st.sampled_from([0.0, 1e-30, -2.5, 1e5, 2e6, -1e40, 1e300, np.nan, np.inf, -np.inf]),
)
clouds = (
    st.integers(1, 24)
    .flatmap(lambda n: st.lists(st.tuples(coord, coord, coord), min_size=n, max_size=n))
    .map(lambda rows: np.array(rows, dtype=np.float64))
)

sane_clouds = (
    st.integers(1, 24)
    .flatmap(
        lambda n: st.lists(
            st.tuples(*[st.floats(-0.5, 0.5, allow_nan=False, width=32)] * 3),
            min_size=n,
            max_size=n,
        )
    )
    .map(lambda rows: np.array(rows, dtype=np.float64))
)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("hypothesis")


def _write(folder: Path, name: str, data: bytes) -> Path:
    p = folder / name
    p.write_bytes(data)
    return p


def _valid(data: CloudData) -> None:
    """What any cloud a reader returns must satisfy."""
    assert isinstance(data, CloudData)
    pts = data.points
    assert pts.dtype == np.float64 and pts.ndim == 2 and pts.shape[1] == 3 and len(pts) >= 1
    assert np.isfinite(pts).all() and np.abs(pts).max() <= MAX_ABS_COORDINATE
    if data.colors is not None:
        assert data.colors.shape == pts.shape
        assert np.isfinite(data.colors).all()
        assert data.colors.min() >= 0.0 and data.colors.max() <= 1.0


def _expected(values: np.ndarray, dtype: str) -> np.ndarray | None:
    """The points a correct reader returns for `values` stored as `dtype`, or None: refused."""
    with np.errstate(over="ignore", invalid="ignore"):
        stored = values.astype(dtype).astype(np.float64)
    stored = stored[np.isfinite(stored).all(axis=1)]
    if len(stored) == 0 or np.abs(stored).max() > MAX_ABS_COORDINATE:
        return None
    return stored


def _read_or_refuse(reader, path: Path):
    """The reader's result, or None when it refused with the library's error naming the file."""
    try:
        data = reader(path)
    except ValueError as exc:
        assert str(path) in str(exc)
        return None
    _valid(data)
    return data


def _exact_or_refused(data, want, ok: bool, kind: str, detail: str) -> None:
    """A well-formed file (`ok`) read back exactly as `want`; a malformed one refused."""
    if not ok:
        assert data is None, f"accepted a malformed {kind} ({detail})"
    else:
        assert data is not None, f"refused a well-formed {kind}"
        np.testing.assert_array_equal(data.points, want)


# -- PLY ------------------------------------------------------------------------------------------
def _ply_bytes(pts, fmt, xyz_type, props, declared) -> bytes:
    order = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "<"}[fmt]
    code = {"float": "f4", "double": "f8"}[xyz_type]
    types = {"x": code, "y": code, "z": code, "red": "u1", "green": "u1", "blue": "u1"}
    types["intensity"] = "f4"
    plytype = {"f4": "float", "f8": "double", "u1": "uchar"}
    header = f"ply\nformat {fmt} 1.0\nelement vertex {declared}\n"
    header += "".join(f"property {plytype[types[p]]} {p}\n" for p in props) + "end_header\n"
    rec = np.zeros(len(pts), dtype=[(p, order + types[p]) for p in props])
    with np.errstate(over="ignore", invalid="ignore"):
        for i, k in enumerate("xyz"):
            if k in props:
                rec[k] = pts[:, i]
    for p in ("red", "green", "blue"):
        if p in props:
            rec[p] = np.arange(len(pts)) % 256
    if fmt == "ascii":
        lines = [" ".join(repr(r[p].item()) for p in props) for r in rec]
        body = ("\n".join(lines) + "\n").encode()
    else:
        body = rec.tobytes()
    return header.encode() + body


ply_props = st.permutations(["x", "y", "z", "red", "green", "blue", "intensity"]).flatmap(
    lambda perm: st.integers(1, 7).map(lambda k: perm[:k])
)


@CASES
@given(
    pts=clouds,
    fmt=st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]),
    xyz_type=st.sampled_from(["float", "double"]),
    props=st.one_of(ply_props, st.just(["x", "y", "z"])),
    delta=st.sampled_from([0, 0, 0, -1, 1, -3, 5]),
)
def test_ply_reads_exactly_what_was_written_or_refuses(folder, pts, fmt, xyz_type, props, delta):
    declared = max(0, len(pts) + delta)
    path = _write(folder, "h.ply", _ply_bytes(pts, fmt, xyz_type, props, declared))
    data = _read_or_refuse(read_ply, path)
    want = _expected(pts, {"float": "f4", "double": "f8"}[xyz_type])
    ok = {"x", "y", "z"} <= set(props) and declared == len(pts) and want is not None
    _exact_or_refused(data, want, ok, "PLY", f"{props}, {declared} vs {len(pts)}")


@CASES
@given(
    pts=sane_clouds,
    fmt=st.sampled_from(["ascii", "binary_little_endian"]),
    cut=st.floats(0.0, 1.0),
    flips=st.lists(st.tuples(st.floats(0, 1), st.integers(1, 255)), max_size=4),
)
def test_ply_truncated_or_damaged_never_returns_garbage(folder, pts, fmt, cut, flips):
    raw = bytearray(_ply_bytes(pts, fmt, "float", ["x", "y", "z"], len(pts)))
    for where, mask in flips:
        raw[int(where * (len(raw) - 1))] ^= mask
    flipped = bool(flips)
    end = int(cut * len(raw))
    data = _read_or_refuse(read_ply, _write(folder, "t.ply", bytes(raw[:end])))
    if data is not None and not flipped:  # only a lost final newline may still read
        np.testing.assert_array_equal(data.points, _expected(pts, "f4"))


@CASES
@given(junk=st.binary(max_size=300), prefix=st.sampled_from([b"", b"ply\n", b"ply\nformat "]))
def test_ply_random_bytes(folder, junk, prefix):
    _read_or_refuse(read_ply, _write(folder, "r.ply", prefix + junk))


# -- PCD ------------------------------------------------------------------------------------------
def _pcd_bytes(pts, kind, size, fields, declared, width_delta) -> bytes:
    code = {4: "f4", 8: "f8"}[size]
    types = {f: code for f in "xyz"} | {"rgb": "u4", "intensity": "f4"}
    sizes = {f: np.dtype(types[f]).itemsize for f in fields}
    letters = {"f": "F", "u": "U"}
    header = (
        f"# .PCD v0.7\nVERSION 0.7\nFIELDS {' '.join(fields)}\n"
        f"SIZE {' '.join(str(sizes[f]) for f in fields)}\n"
        f"TYPE {' '.join(letters[np.dtype(types[f]).kind] for f in fields)}\n"
        f"COUNT {' '.join('1' for _ in fields)}\nWIDTH {declared + width_delta}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {declared}\nDATA {kind}\n"
    )
    rec = np.zeros(len(pts), dtype=[(f, "<" + types[f]) for f in fields])
    with np.errstate(over="ignore", invalid="ignore"):
        for i, k in enumerate("xyz"):
            if k in fields:
                rec[k] = pts[:, i]
    if "rgb" in fields:
        rec["rgb"] = np.arange(len(pts)) * 0x010203
    if kind == "ascii":
        body = ("\n".join(" ".join(repr(r[f].item()) for f in fields) for r in rec) + "\n").encode()
    else:
        body = rec.tobytes()
    return header.encode() + body


pcd_fields = st.permutations(["x", "y", "z", "rgb", "intensity"]).flatmap(
    lambda perm: st.integers(1, 5).map(lambda k: perm[:k])
)


@CASES
@given(
    pts=clouds,
    kind=st.sampled_from(["ascii", "binary"]),
    size=st.sampled_from([4, 8]),
    fields=st.one_of(pcd_fields, st.just(["x", "y", "z"])),
    delta=st.sampled_from([0, 0, 0, -1, 2]),
    width_delta=st.sampled_from([0, 0, 0, 1]),
)
def test_pcd_reads_exactly_what_was_written_or_refuses(
    folder, pts, kind, size, fields, delta, width_delta
):
    declared = max(0, len(pts) + delta)
    path = _write(folder, "h.pcd", _pcd_bytes(pts, kind, size, fields, declared, width_delta))
    data = _read_or_refuse(read_pcd, path)
    want = _expected(pts, {4: "f4", 8: "f8"}[size])
    ok = {"x", "y", "z"} <= set(fields) and declared == len(pts) and width_delta == 0
    ok = ok and want is not None
    _exact_or_refused(data, want, ok, "PCD", f"{fields}, {declared} vs {len(pts)}")


@CASES
@given(
    pts=sane_clouds,
    kind=st.sampled_from(["ascii", "binary"]),
    cut=st.floats(0.0, 1.0),
    junk=st.binary(max_size=40),
)
def test_pcd_truncated_or_padded_never_returns_garbage(folder, pts, kind, cut, junk):
    raw = _pcd_bytes(pts, kind, 4, ["x", "y", "z"], len(pts), 0)
    damaged = raw[: int(cut * len(raw))] + junk
    data = _read_or_refuse(read_pcd, _write(folder, "t.pcd", damaged))
    if data is not None and damaged.rstrip() == raw.rstrip():
        np.testing.assert_array_equal(data.points, _expected(pts, "f4"))


@CASES
@given(junk=st.binary(max_size=300), prefix=st.sampled_from([b"", b"FIELDS x y z\nPOINTS 3\n"]))
def test_pcd_random_bytes(folder, junk, prefix):
    _read_or_refuse(read_pcd, _write(folder, "r.pcd", prefix + junk + b"\nDATA binary\n" + junk))


# -- NPZ ------------------------------------------------------------------------------------------
npz_arrays = st.one_of(
    clouds,
    st.builds(
        lambda shape, dt: np.zeros(shape, dtype=dt),
        st.tuples(st.integers(0, 5), st.integers(0, 5)),
        st.sampled_from(["f4", "f8", "i4", "u1", "bool", "U3", "c16"]),
    ),
    st.builds(np.zeros, st.tuples(st.integers(0, 3), st.integers(0, 3), st.integers(0, 4))),
)


@CASES
@given(
    points=npz_arrays,
    colors=st.one_of(st.none(), npz_arrays),
    key=st.sampled_from(["points", "points", "xyz"]),
)
def test_npz_reads_exactly_what_was_written_or_refuses(folder, points, colors, key):
    buf = io.BytesIO()
    arrays = {key: points} | ({} if colors is None else {"colors": colors})
    np.savez(buf, **arrays)
    data = _read_or_refuse(read_npz, _write(folder, "h.npz", buf.getvalue()))
    good = key == "points" and points.dtype.kind in "fiu" and points.ndim == 2
    good = good and points.shape[1:] == (3,)
    if not good:
        assert data is None
    elif data is not None and (colors is None):
        want = _expected(points, "f8")
        np.testing.assert_array_equal(data.points, want)


@CASES
@given(
    pts=sane_clouds,
    cut=st.floats(0.0, 1.0),
    flip=st.integers(0, 10_000),
)
def test_npz_truncated_or_damaged_never_returns_garbage(folder, pts, cut, flip):
    buf = io.BytesIO()
    np.savez_compressed(buf, points=pts)
    raw = bytearray(buf.getvalue())
    raw[flip % len(raw)] ^= 0x40
    _read_or_refuse(read_npz, _write(folder, "t.npz", bytes(raw[: int(cut * len(raw)) + 1])))


@CASES
@given(junk=st.binary(max_size=300))
def test_npz_random_bytes(folder, junk):
    zbuf = io.BytesIO()
    with zipfile.ZipFile(zbuf, "w") as z:
        z.writestr("points.npy", junk)
    _read_or_refuse(read_npz, _write(folder, "r.npz", junk))
    _read_or_refuse(read_npz, _write(folder, "z.npz", zbuf.getvalue()))


# -- depth PNG ------------------------------------------------------------------------------------
@CASES
@given(
    shape=st.sampled_from([(12, 16), (12, 16, 3), (1, 1), (3, 40)]),
    dtype=st.sampled_from(["u2", "u2", "u1"]),
    fill=st.integers(0, 65535),
    zeros=st.floats(0.0, 1.0),
    cut=st.one_of(st.none(), st.floats(0.0, 1.0)),
)
def test_depth_png_reads_the_depth_or_refuses(folder, shape, dtype, fill, zeros, cut):
    rng = np.random.default_rng(fill)
    dtype = "u1" if len(shape) == 3 else dtype  # PNG has no 16-bit RGB in Pillow
    img = rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True).astype(dtype)
    img[rng.random(shape) < zeros] = 0
    buf = io.BytesIO()
    iio.imwrite(buf, img, extension=".png")
    raw = buf.getvalue()
    if cut is not None:
        raw = raw[: int(cut * len(raw))]
    data = _read_or_refuse(lambda p: read_depth_png(p, K), _write(folder, "d.png", raw))
    if cut is None and img.ndim == 2 and dtype == "u2" and (img > 0).any():
        assert data is not None
        assert len(data) == int((img > 0).sum())
        np.testing.assert_allclose(np.sort(data.points[:, 2]), np.sort(img[img > 0] * 0.001))
    elif cut is None:
        assert data is None


# -- validators -----------------------------------------------------------------------------------
@CASES
@given(pts=clouds, min_distinct=st.integers(1, 30))
def test_cloud_validators_accept_only_sane_clouds(pts, min_distinct):
    try:
        arr = check_cloud(pts, "c")
    except ValueError as exc:
        assert str(exc).startswith("c: ") and not np.isfinite(pts).all()
    else:
        assert np.isfinite(arr).all()
    try:
        arr = check_object_cloud(pts, "c", min_distinct=min_distinct)
    except ValueError as exc:
        assert str(exc).startswith("c: ")
    else:
        extent = (arr.max(0) - arr.min(0)).max()
        assert 0.005 <= extent <= 2.0 and len(np.unique(arr, axis=0)) >= min_distinct
