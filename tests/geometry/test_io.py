"""Cloud readers and writers: every format round-trips a fixture made here, and malformed files
fail with the file's name and the reason."""

import numpy as np
import pytest

from deformernet.geometry.io import (
    Intrinsics,
    decode_pointcloud2,
    depth_to_cloud,
    iter_rosbag_clouds,
    read_cloud,
    read_depth_png,
    rosbag_topics,
    write_cloud,
)

RNG = np.random.default_rng(7)
POINTS = RNG.uniform(-0.2, 0.2, (60, 3))
COLORS_U8 = RNG.integers(0, 256, (60, 3)).astype(np.uint8)


# -- PLY / PCD / NPZ ------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix, atol", [(".ply", 0.0), (".pcd", 1e-7), (".npz", 0.0)])
def test_write_read_round_trip_with_colors(tmp_path, suffix, atol):
    path = write_cloud(tmp_path / f"c{suffix}", POINTS, COLORS_U8)
    data = read_cloud(path)
    assert data.points.shape == (60, 3)
    np.testing.assert_allclose(data.points, POINTS, atol=atol, rtol=1e-6 if atol else 0)
    np.testing.assert_allclose(data.colors, COLORS_U8 / 255.0, atol=0.5 / 255)
    assert str(path) in data.source
    assert not list(tmp_path.glob(".*")), "no temporary file may be left behind"


def test_ascii_ply_written_by_hand(tmp_path):
    p = tmp_path / "hand.ply"
    rows = "\n".join(f"{x} {y} {z} 255 0 10" for x, y, z in POINTS[:5])
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"end_header\n{rows}\n"
    )
    data = read_cloud(p)
    np.testing.assert_allclose(data.points, POINTS[:5], atol=1e-6)
    np.testing.assert_allclose(data.colors[0], [1.0, 0.0, 10 / 255], atol=1e-6)


def test_pcd_with_nan_points_drops_them(tmp_path):
    p = tmp_path / "organized.pcd"
    rows = ["0.1 0.2 0.3", "nan nan nan", "0.4 0.5 0.6"]
    p.write_text(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        "WIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n"
        + "\n".join(rows)
        + "\n"
    )
    data = read_cloud(p)
    assert data.dropped_invalid == 1
    np.testing.assert_allclose(data.points, [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], atol=1e-6)


def test_npz_points_only_and_float_colors(tmp_path):
    p = tmp_path / "a.npz"
    np.savez(p, points=POINTS.astype(np.float32))
    data = read_cloud(p)
    assert data.colors is None
    np.testing.assert_allclose(data.points, POINTS, atol=1e-7)
    np.savez(p, points=POINTS, colors=COLORS_U8.astype(np.float64))  # 0-255 floats
    np.testing.assert_allclose(read_cloud(p).colors, COLORS_U8 / 255.0)


@pytest.mark.parametrize(
    "name, content, match",
    [
        ("bad.ply", b"hello world\n", "not a PLY file"),
        ("nohdr.ply", b"ply\nformat ascii 1.0\nelement vertex 3\n", "no 'end_header'"),
        ("bad.pcd", b"VERSION 0.7\nWIDTH 3\n", "not a PCD file"),
        ("bad.npz", b"PK\x03\x04 definitely not a zip", "not a readable NPZ"),
        ("bad.bag", b"#ROSBAG V2.0\ngarbage", "not a readable ROS bag"),
        ("bad.png", b"\x89PNG\r\n\x1a\n broken", "not a readable image"),
        ("a.xyz", b"1 2 3\n", "unknown cloud format"),
    ],
)
def test_malformed_files_name_the_file_and_the_reason(tmp_path, name, content, match):
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.raises(ValueError, match=match) as err:
        read_cloud(p, intrinsics=Intrinsics(500, 500, 2, 2))
    assert str(p) in str(err.value)


def test_truncated_binary_ply_and_pcd_are_refused(tmp_path):
    for suffix, match in ((".ply", "truncated PLY"), (".pcd", "malformed or truncated PCD")):
        good = write_cloud(tmp_path / f"g{suffix}", POINTS)
        bad = tmp_path / f"t{suffix}"
        bad.write_bytes(good.read_bytes()[:-40])
        with pytest.raises(ValueError, match=match) as err:
            read_cloud(bad)
        assert str(bad) in str(err.value)


def test_npz_without_points_or_with_pickles_is_refused(tmp_path):
    p = tmp_path / "k.npz"
    np.savez(p, xyz=POINTS)
    with pytest.raises(ValueError, match=r"k.npz: NPZ has no 'points' array \(keys: \['xyz'\]\)"):
        read_cloud(p)
    np.savez(p, points=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="k.npz: cannot read its arrays"):
        read_cloud(p)
    np.savez(p, points=np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"k.npz: points must be \(N, 3\)"):
        read_cloud(p)


def test_missing_files_raise_file_not_found_with_the_name(tmp_path):
    for name in ("none.ply", "none.pcd", "none.npz", "none.bag", "none.png"):
        with pytest.raises(FileNotFoundError, match=name):
            read_cloud(tmp_path / name)


def test_write_cloud_refuses_bad_input(tmp_path):
    with pytest.raises(ValueError, match="can write"):
        write_cloud(tmp_path / "a.txt", POINTS)
    with pytest.raises(ValueError, match="NaN"):
        write_cloud(tmp_path / "a.ply", np.full((3, 3), np.nan))


# -- ROS bags -------------------------------------------------------------------------------------
def _cloud_message(typestore, ros1: bool, points, colors, height=1, pad=8, big=False):
    """A PointCloud2 built by hand: x y z float32, rgb packed float32 at offset 16, padded rows."""
    PointCloud2 = typestore.types["sensor_msgs/msg/PointCloud2"]
    PointField = typestore.types["sensor_msgs/msg/PointField"]
    Header = typestore.types["std_msgs/msg/Header"]
    Time = typestore.types["builtin_interfaces/msg/Time"]
    n = len(points)
    width = n // height
    order = ">" if big else "<"
    dt = np.dtype(
        {
            "names": ["x", "y", "z", "rgb"],
            "formats": [order + "f4"] * 3 + [order + "u4"],
            "offsets": [0, 4, 8, 16],
            "itemsize": 32,
        }
    )
    rec = np.zeros(n, dtype=dt)
    rec["x"], rec["y"], rec["z"] = points.T
    c = colors.astype(np.uint32)
    rec["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    rows = rec.view(np.uint8).reshape(height, width * 32)
    data = np.concatenate([rows, np.zeros((height, pad), np.uint8)], axis=1).reshape(-1)
    header = (
        Header(seq=0, stamp=Time(sec=1, nanosec=0), frame_id="cam")
        if ros1
        else Header(stamp=Time(sec=1, nanosec=0), frame_id="cam")
    )
    fields = [
        PointField(name=k, offset=o, datatype=7, count=1)
        for k, o in (("x", 0), ("y", 4), ("z", 8), ("rgb", 16))
    ]
    return PointCloud2(
        header=header,
        height=height,
        width=width,
        fields=fields,
        is_bigendian=big,
        point_step=32,
        row_step=width * 32 + pad,
        data=data,
        is_dense=False,
    )


def _write_bag(path, ros1: bool, clouds, topic="/camera/points", extra_topic=None):
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        writer, serialize = Writer(path, version=9), store.serialize_cdr
    msgtype = "sensor_msgs/msg/PointCloud2"
    with writer:
        conn = writer.add_connection(topic, msgtype, typestore=store)
        for k, (pts, cols) in enumerate(clouds):
            msg = _cloud_message(store, ros1, pts, cols, height=2)
            writer.write(conn, 1_000_000_000 + k, serialize(msg, msgtype))
        if extra_topic:
            other = writer.add_connection(extra_topic, msgtype, typestore=store)
            msg = _cloud_message(store, ros1, *clouds[0], height=2)
            writer.write(other, 5_000_000_000, serialize(msg, msgtype))


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_rosbag_pointcloud2_round_trip(tmp_path, ros1):
    pts2 = POINTS[:40] + 1.0
    pts2[3] = np.nan  # a missing return
    path = tmp_path / ("rec.bag" if ros1 else "rec_ros2")
    _write_bag(path, ros1, [(POINTS[:40], COLORS_U8[:40]), (pts2, COLORS_U8[:40])])
    assert rosbag_topics(path) == {"/camera/points": 2}
    first = read_cloud(path)
    np.testing.assert_allclose(first.points, POINTS[:40], atol=1e-7)
    np.testing.assert_allclose(first.colors, COLORS_U8[:40] / 255.0)
    last = read_cloud(path, index=-1)
    assert last.dropped_invalid == 1 and len(last) == 39
    np.testing.assert_allclose(last.points, np.delete(pts2, 3, axis=0), atol=1e-6)
    stamps = [s for s, _ in iter_rosbag_clouds(path)]
    assert stamps == [1_000_000_000, 1_000_000_001]
    with pytest.raises(ValueError, match="only 2 messages"):
        read_cloud(path, index=5)


def test_rosbag_topic_choice_and_errors(tmp_path):
    path = tmp_path / "two.bag"
    _write_bag(path, True, [(POINTS[:40], COLORS_U8[:40])], extra_topic="/other/points")
    with pytest.raises(ValueError, match="several PointCloud2 topics"):
        read_cloud(path)
    assert len(read_cloud(path, topic="/other/points")) == 40
    with pytest.raises(ValueError, match=r"two.bag: no PointCloud2 topic '/nope'"):
        read_cloud(path, topic="/nope")


def test_pointcloud2_decoder_big_endian_and_truncated():
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    msg = _cloud_message(store, False, POINTS[:10], COLORS_U8[:10], height=1, pad=0, big=True)
    data = decode_pointcloud2(msg, "m")
    np.testing.assert_allclose(data.points, POINTS[:10], atol=1e-7)
    np.testing.assert_allclose(data.colors, COLORS_U8[:10] / 255.0)
    msg.data = msg.data[:-5]
    with pytest.raises(ValueError, match="m: data has 315 bytes.*truncated"):
        decode_pointcloud2(msg, "m")
    msg.fields = [f for f in msg.fields if f.name != "z"]
    with pytest.raises(ValueError, match="no z field"):
        decode_pointcloud2(msg, "m")


# -- depth PNG ------------------------------------------------------------------------------------
def test_depth_png_unprojects_with_the_intrinsics(tmp_path):
    import imageio.v3 as iio

    depth_mm = np.zeros((4, 5), np.uint16)
    depth_mm[1, 2] = 500
    depth_mm[3, 4] = 1200
    p = tmp_path / "d.png"
    iio.imwrite(p, depth_mm)
    k = Intrinsics(fx=100.0, fy=200.0, cx=2.0, cy=1.0)
    data = read_cloud(p, intrinsics=k)
    expected = np.array([[0.0, 0.0, 0.5], [(4 - 2) * 1.2 / 100, (3 - 1) * 1.2 / 200, 1.2]])
    np.testing.assert_allclose(data.points, expected, atol=1e-12)
    # Another scale (0.1 mm units) and a mask that keeps one pixel.
    mask = np.zeros((4, 5), bool)
    mask[3, 4] = True
    scaled = read_depth_png(p, k, depth_scale=0.0001, mask=mask)
    np.testing.assert_allclose(scaled.points, expected[1:] / 10, atol=1e-12)
    with pytest.raises(ValueError, match="needs camera intrinsics"):
        read_cloud(p)
    iio.imwrite(tmp_path / "e.png", np.zeros((4, 5), np.uint8) + 3)
    with pytest.raises(ValueError, match="e.png: expected a 16-bit depth PNG"):
        read_cloud(tmp_path / "e.png", intrinsics=k)
    iio.imwrite(tmp_path / "z.png", np.zeros((4, 5), np.uint16))
    with pytest.raises(ValueError, match="z.png: no valid depth pixel"):
        read_cloud(tmp_path / "z.png", intrinsics=k)
    with pytest.raises(ValueError, match="fx, fy must be positive"):
        depth_to_cloud(np.ones((2, 2)), Intrinsics(0, 1, 0, 0))


# -- structure checks ----------------------------------------------------------------------------
PLY_XYZ = "property float x\nproperty float y\nproperty float z\n"


def test_ply_whose_body_is_shorter_or_longer_than_its_header_is_refused(tmp_path):
    rows = "".join(f"{x} {y} {z}\n" for x, y, z in POINTS)
    for declared, match in ((120, "early end-of-file"), (30, "60 data lines.*declares 30")):
        p = tmp_path / f"n{declared}.ply"
        head = f"ply\nformat ascii 1.0\nelement vertex {declared}\n{PLY_XYZ}end_header\n"
        p.write_text(head + rows)
        with pytest.raises(ValueError, match=match) as err:
            read_cloud(p)
        assert str(p) in str(err.value)
    good = write_cloud(tmp_path / "g.ply", POINTS)
    (tmp_path / "long.ply").write_bytes(good.read_bytes() + b"\x00" * 24)
    with pytest.raises(ValueError, match="24 bytes after the 60 vertices"):
        read_cloud(tmp_path / "long.ply")


def test_ply_without_z_or_with_a_list_coordinate_is_refused(tmp_path):
    p = tmp_path / "xy.ply"
    head = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    p.write_text(head + "end_header\n1 2\n3 4\n5 6\n")
    with pytest.raises(ValueError, match=r"xy.ply: PLY vertex has no z property"):
        read_cloud(p)
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        "property list uchar float z\nend_header\n1 2 2 3 4\n"
    )
    with pytest.raises(ValueError, match="'z' is a list"):
        read_cloud(p)


def test_pcd_structure_is_checked(tmp_path):
    head = (
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {w}\nHEIGHT 1\n"
        "POINTS {n}\nDATA ascii\n"
    )
    rows = "".join(f"{x} {y} {z}\n" for x, y, z in POINTS)
    cases = [
        (head.format(w=100, n=100) + rows, "declares 100 points, the body has 60 lines"),
        (head.format(w=30, n=30) + rows, "declares 30 points, the body has 60 lines"),
        (head.format(w=61, n=60) + rows, "POINTS 60, WIDTH x HEIGHT 61"),
        (head.format(w=60, n=60).replace("SIZE 4 4 4", "SIZE 4 4") + rows, "differ in length"),
        (head.format(w=60, n=60).replace("TYPE F F F", "TYPE F F Q") + rows, "field z: TYPE Q"),
    ]
    for k, (text, match) in enumerate(cases):
        p = tmp_path / f"c{k}.pcd"
        p.write_text(text)
        with pytest.raises(ValueError, match=match) as err:
            read_cloud(p)
        assert str(p) in str(err.value)


@pytest.mark.parametrize("ascii_, compressed", [(True, False), (False, False), (False, True)])
def test_pcd_written_by_open3d_reads_back(tmp_path, ascii_, compressed):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(POINTS))
    pcd.colors = o3d.utility.Vector3dVector(COLORS_U8 / 255.0)
    p = str(tmp_path / "o.pcd")
    assert o3d.io.write_point_cloud(p, pcd, write_ascii=ascii_, compressed=compressed)
    data = read_cloud(p)
    np.testing.assert_allclose(data.points, POINTS, atol=1e-7)
    np.testing.assert_allclose(data.colors, COLORS_U8 / 255.0, atol=0.5 / 255)
    if compressed:  # a cut or malformed LZF stream is refused, not decoded into garbage
        raw = open(p, "rb").read()
        open(p, "wb").write(raw[:-10])
        with pytest.raises(ValueError, match="truncated PCD"):
            read_cloud(p)
        at = raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n") + 8
        open(p, "wb").write(raw[:at] + b"\xe0\xff" + raw[at + 2 :])  # reference before start
        with pytest.raises(ValueError, match="corrupt PCD compressed body"):
            read_cloud(p)


def test_written_clouds_have_normal_file_permissions(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        for suffix in (".ply", ".pcd", ".npz"):
            p = write_cloud(tmp_path / f"m{suffix}", POINTS)
            assert p.stat().st_mode & 0o777 == 0o644, suffix
    finally:
        os.umask(old)


def test_npz_members_must_be_numeric_arrays(tmp_path):
    p = tmp_path / "s.npz"
    np.savez(p, points=np.array([["a", "b", "c"]]))
    with pytest.raises(ValueError, match="must hold numbers"):
        read_cloud(p)


def test_ply_colour_types_other_than_uchar(tmp_path):
    head = "ply\nformat ascii 1.0\nelement vertex 2\n" + PLY_XYZ
    for kind, rows, ok in (
        ("ushort", "0 0 0 255 0 10\n1 1 1 0 0 0\n", True),
        ("char", "0 0 0 -5 0 10\n1 1 1 0 0 0\n", False),
        ("ushort", "0 0 0 256 0 10\n1 1 1 0 0 0\n", False),
    ):
        p = tmp_path / f"{kind}.ply"
        props = "".join(f"property {kind} {c}\n" for c in ("red", "green", "blue"))
        p.write_text(head + props + "end_header\n" + rows)
        if ok:
            np.testing.assert_allclose(read_cloud(p).colors[0], [1.0, 0.0, 10 / 255])
        else:
            with pytest.raises(ValueError, match="colour values outside 0..255"):
                read_cloud(p)
