"""ROS bags read in place: real KITTI scans and a real CARMEN log written with rosbags' own writers as
ROS 1, ROS 2 sqlite3, ROS 2 MCAP and bare MCAP logs; every PointCloud2 / LaserScan / Image layout the
reader claims; topic choice; broken logs (one DatasetError naming the file)."""
from __future__ import annotations

import gzip
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from schemas.errors import DatasetError  # noqa: E402
from stages.io import bagstream, rosmsgs, spacing  # noqa: E402
from tests.bagfiles import KINDS, BagWriter, bare_mcap, kitti_clouds, write_kitti_bag  # noqa: E402

LOG_FORMATS = KINDS + ("bare-mcap",)


def _log_path(tmp: Path, fmt: str, name: str) -> tuple[Path, str]:
    kind = "mcap" if fmt == "bare-mcap" else fmt
    return tmp / (name + (".bag" if kind == "ros1" else "")), kind


def _finish(path: Path, fmt: str) -> Path:
    return bare_mcap(path) if fmt == "bare-mcap" else path


def _read_all(path: Path, log: bagstream.BagLog) -> list[np.ndarray]:
    return [bagstream.read_frame(path, log.topic, k, int(log.log_ns[k]), int(log.dup[k])) for k in range(len(log.log_ns))]


@pytest.fixture(scope="module")
def kitti(shared_data) -> list[np.ndarray]:
    return kitti_clouds(shared_data / "kitti00_scans")


@pytest.mark.parametrize("fmt", LOG_FORMATS)
def test_kitti_pointcloud2_bytes_identical_to_bin(kitti, tmp_path, fmt):
    path, kind = _log_path(tmp_path, fmt, "kitti")
    path = _finish(write_kitti_bag(path, kind, kitti), fmt)
    assert bagstream.is_bag_path(path)
    log = bagstream.open_log(path)  # the only sensor topic: chosen without --topic
    assert (log.topic, log.modality, len(log.log_ns)) == ("/velodyne_points", "lidar", 6)
    assert log.stamp_source == "header"
    assert np.allclose(np.diff(log.stamps), 0.1)
    for got, pts in zip(_read_all(path, log), kitti):
        want = np.ascontiguousarray(pts[:, :3])  # what the .bin reader gives
        assert got.dtype == np.float32 and got.tobytes() == want.tobytes()


LAYOUTS = {
    "float64": dict(dtype="<f8"),
    "padding-inside-point": dict(pad=4),
    "no-intensity": dict(intensity=False),
    "fields-reordered": dict(order=("z", "x", "y")),
    "big-endian": dict(big_endian=True),
    "organised-row-padding": dict(height=4, row_pad=12),
}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_pointcloud2_layouts(kitti, tmp_path, layout):
    pts = kitti[0][:4000]  # 4000 real points: divisible by the organised height
    path = write_kitti_bag(tmp_path / "l.bag", "ros1", [pts], **LAYOUTS[layout])
    log = bagstream.open_log(path)
    got = _read_all(path, log)[0]
    assert got.dtype == np.float32 and got.tobytes() == np.ascontiguousarray(pts[:, :3]).tobytes()


def test_organised_cloud_drops_no_returns(kitti, tmp_path):
    pts = kitti[1][:4000].copy()
    pts[::7, :3] = np.nan  # an organised cloud marks no-returns with NaN
    pts[3, 0] = np.inf
    path = write_kitti_bag(tmp_path / "o", "sqlite3", [pts], height=8)
    got = _read_all(path, bagstream.open_log(path))[0]
    ok = np.isfinite(pts[:, :3]).all(axis=1)
    assert got.tobytes() == np.ascontiguousarray(pts[ok, :3]).tobytes()


def test_pointcloud2_without_xyz_is_one_line_error(tmp_path, kitti):
    with BagWriter(tmp_path / "b.bag", "ros1") as w:
        msg = w.pointcloud2(kitti[0][:100], 10**18)
        msg.fields[0].name = "range"
        w.write("/points", "sensor_msgs/msg/PointCloud2", 10**18, msg)
    log = bagstream.open_log(tmp_path / "b.bag")
    with pytest.raises(DatasetError, match=r"b\.bag: topic /points message 0: PointCloud2 has no field x"):
        _read_all(tmp_path / "b.bag", log)


# --------------------------------------------------------------------------------------------------
# a real 2D laser log as LaserScan + Odometry (+ a decoy topic)


def _flaser(path: Path, limit: int):
    """(ranges, odometry x y theta, timestamp) of the first `limit` FLASER lines of a CARMEN log."""
    out = []
    for line in gzip.open(path, "rt"):
        tok = line.split()
        if tok and tok[0] == "FLASER":
            n = int(tok[1])
            vals = [float(t) for t in tok[2: n + 9]]
            out.append((np.array(vals[:n]), vals[n + 3: n + 6], vals[n + 6]))
            if len(out) == limit:
                break
    return out


def _write_carmen_bag(path: Path, kind: str, scans, decoy_odometry: bool = False):
    no_return = min(0.98 * max(float(r.max()) for r, _, _ in scans), 50.0)
    with BagWriter(path, kind) as w:
        for k, (ranges, (x, y, th), stamp) in enumerate(scans):
            t = int(round(stamp * 1e9))
            n = len(ranges)
            w.write("/diagnostics", "std_msgs/msg/String", t, w.string(f"scan {k}"))  # decoy
            w.write("/odom", "nav_msgs/msg/Odometry", t, w.odometry(x, y, th, t))
            if decoy_odometry:
                w.write("/odom_filtered", "nav_msgs/msg/Odometry", t, w.odometry(-x, y, th, t))
            w.write("/scan", "sensor_msgs/msg/LaserScan", t + 1000, w.laserscan(
                ranges, t, -math.pi / 2, math.pi / (n - 1), 0.0, float(np.nextafter(np.float32(no_return), 0))))
    return no_return


@pytest.mark.parametrize("fmt", LOG_FORMATS)
def test_carmen_laserscan_and_odometry(shared_data, tmp_path, fmt):
    scans = _flaser(shared_data / "carmen" / "fhw-corrected.log.gz", 40)
    path, kind = _log_path(tmp_path, fmt, "fhw")
    no_return = _write_carmen_bag(path, kind, scans)
    path = _finish(path, fmt)
    log = bagstream.open_log(path)  # /diagnostics is no sensor, /odom the only odometry
    assert (log.topic, log.odom_topic, log.modality) == ("/scan", "/odom", "lidar")
    assert np.allclose(log.stamps, [s for _, _, s in scans], atol=1e-6)  # header stamps, not receive times
    for got, (ranges, (x, y, th), _), pose in zip(_read_all(path, log), scans, log.odometry):
        r32 = ranges.astype(np.float32).astype(np.float64)
        a = np.linspace(-math.pi / 2, math.pi / 2, len(ranges))
        keep = (r32 > 0) & (r32 < np.float32(no_return))
        want = np.stack([r32[keep] * np.cos(a[keep]), r32[keep] * np.sin(a[keep]), 0 * a[keep]], axis=1)
        assert got.shape == want.shape and np.allclose(got, want, atol=1e-5)
        assert np.allclose(pose[:2, 3], [x, y]) and math.isclose(math.atan2(pose[1, 0], pose[0, 0]),
                                                                  math.atan2(math.sin(th), math.cos(th)), abs_tol=1e-9)


def test_odometry_choice(shared_data, tmp_path):
    scans = _flaser(shared_data / "carmen" / "fhw-corrected.log.gz", 5)
    _write_carmen_bag(tmp_path / "two.bag", "ros1", scans, decoy_odometry=True)
    assert bagstream.open_log(tmp_path / "two.bag").odometry is None  # two odometry topics: none guessed
    log = bagstream.open_log(tmp_path / "two.bag", odom_topic="/odom_filtered")
    assert np.allclose(log.odometry[:, 0, 3], [-x for _, (x, _, _), _ in scans])
    with pytest.raises(DatasetError, match="no odometry topic '/odm'"):
        bagstream.open_log(tmp_path / "two.bag", odom_topic="/odm")
    with pytest.raises(DatasetError, match="topic /scan holds sensor_msgs/msg/LaserScan, not nav_msgs"):
        bagstream.open_log(tmp_path / "two.bag", odom_topic="/scan")


def test_odometry_interpolated_between_messages():
    t = np.array([0.0, 1.0])
    q = [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]  # 90 degrees about z
    poses = np.array([[0, 0, 0, 0, 0, 0, 1], [2, 4, 0, *q]], dtype=float)
    out = rosmsgs.interpolate_poses(t, poses, np.array([-1.0, 0.5, 3.0]))
    assert np.allclose(out[0], np.eye(4)) and np.allclose(out[1][:3, 3], [1, 2, 0])
    assert math.isclose(math.atan2(out[1][1, 0], out[1][0, 0]), math.pi / 4)
    assert np.allclose(out[2][:3, 3], [2, 4, 0])


def test_laserscan_semantics():
    class Scan:  # a decoded message: just its fields
        angle_min, angle_increment, range_min, range_max = -math.pi, math.pi / 2, 0.5, 10.0
        ranges = np.array([1.0, np.nan, 0.2, np.inf, 10.0, 11.0], dtype=np.float32)
    pts = rosmsgs.laserscan_xyz(Scan)  # 360 degrees and beyond: beam 4 at +pi
    assert np.allclose(pts, [[-1, 0, 0], [-10, 0, 0]], atol=1e-5)


# --------------------------------------------------------------------------------------------------
# panoramas


def _panorama(h=32, w=96) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([(xx * 255 // w), (yy * 255 // h), (xx * yy) % 256], axis=2).astype(np.uint8)


@pytest.mark.parametrize("encoding,row_pad", [("rgb8", 0), ("bgr8", 5)])
def test_image_panorama(tmp_path, encoding, row_pad):
    img = _panorama()
    with BagWriter(tmp_path / "cam", "mcap") as w:
        for k in range(3):
            w.write("/pano", "sensor_msgs/msg/Image", 10**18 + k, w.image(np.roll(img, k, 1), 10**18 + k, encoding, row_pad))
    log = bagstream.open_log(tmp_path / "cam")
    assert log.modality == "panorama"
    for k, got in enumerate(_read_all(tmp_path / "cam", log)):
        assert got.dtype == np.uint8 and np.array_equal(got, np.roll(img, k, 1))


def test_compressed_panorama_and_a_portrait_image(tmp_path):
    img = _panorama()
    with BagWriter(tmp_path / "c.bag", "ros1") as w:
        w.write("/pano/compressed", "sensor_msgs/msg/CompressedImage", 10**18, w.compressed(img, 10**18, "png"))
        w.write("/pano/compressed", "sensor_msgs/msg/CompressedImage", 10**18 + 1,
                w.compressed(img.transpose(1, 0, 2), 10**18 + 1, "png"))
    log = bagstream.open_log(tmp_path / "c.bag")
    assert np.array_equal(bagstream.read_frame(tmp_path / "c.bag", log.topic, 0, int(log.log_ns[0])), img)
    with pytest.raises(DatasetError, match="message 1: image is 32x96: an equirectangular panorama"):
        bagstream.read_frame(tmp_path / "c.bag", log.topic, 1, int(log.log_ns[1]))


# --------------------------------------------------------------------------------------------------
# choosing the topic, bad logs


@pytest.fixture()
def two_sensor_bag(tmp_path, kitti) -> Path:
    path = tmp_path / "two.bag"
    with BagWriter(path, "ros1") as w:
        for k in range(3):
            t = 10**18 + k * 10**8
            w.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", t, w.pointcloud2(kitti[k][:500], t))
            w.write("/scan", "sensor_msgs/msg/LaserScan", t, w.laserscan(np.ones(10), t, 0, 0.1, 0, 5))
            w.write("/chatter", "std_msgs/msg/String", t, w.string("hi"))
        w.writer.add_connection("/empty_points", "sensor_msgs/msg/PointCloud2", typestore=w.ts)
    return path


def test_topic_choice(two_sensor_bag):
    with pytest.raises(DatasetError) as err:
        bagstream.open_log(two_sensor_bag)
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"{two_sensor_bag}: several sensor topics; choose one with --topic")
    assert "/velodyne_points (sensor_msgs/msg/PointCloud2, 3 messages)" in text
    assert "/scan (sensor_msgs/msg/LaserScan, 3 messages)" in text and "/chatter" not in text
    assert bagstream.open_log(two_sensor_bag, topic="/scan").modality == "lidar"
    for topic, problem in (("/nope", "no topic '/nope' in the log; topics: /chatter"),
                           ("/chatter", "topic /chatter holds std_msgs/msg/String, not a supported sensor type"),
                           ("/empty_points", "topic /empty_points has no messages")):
        with pytest.raises(DatasetError, match=problem):
            bagstream.open_log(two_sensor_bag, topic=topic)


def test_inspect(two_sensor_bag):
    topics = {t.topic: t for t in bagstream.inspect_log(two_sensor_bag)}
    assert set(topics) == {"/velodyne_points", "/scan", "/chatter", "/empty_points"}
    assert topics["/scan"].count == 3 and math.isclose(topics["/scan"].rate_hz, 10.0)
    assert [topics[t].role for t in ("/velodyne_points", "/scan", "/chatter")] == ["lidar", "lidar", "unsupported"]
    assert topics["/empty_points"].count == 0 and topics["/empty_points"].rate_hz is None


def _cut(src: Path, dst: Path, fraction: float) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def test_broken_logs_are_one_line_errors(kitti, tmp_path):
    clouds = [c[:2000] for c in kitti]
    ros1 = write_kitti_bag(tmp_path / "k.bag", "ros1", clouds)
    mcap = bare_mcap(write_kitti_bag(tmp_path / "m", "mcap", clouds))
    sql = write_kitti_bag(tmp_path / "s", "sqlite3", clouds)
    raw = bytearray(ros1.read_bytes())
    at = raw.find(b"index_pos=")
    raw[at + 10: at + 18] = bytes(8)  # what an interrupted `rosbag record` leaves: no index
    (tmp_path / "unindexed.bag").write_bytes(bytes(raw))
    cut_sql = tmp_path / "s_cut"
    shutil.copytree(sql, cut_sql)
    db = next(cut_sql.glob("*.db3"))
    _cut(db, db, 0.5)
    (tmp_path / "empty.bag").write_bytes(b"")
    (tmp_path / "text.mcap").write_text("not a bag\n" * 20)
    cases = {_cut(ros1, tmp_path / "cut.bag", 0.5): "truncated or its index is damaged",
             tmp_path / "unindexed.bag": "not indexed",
             _cut(mcap, tmp_path / "cut.mcap", 0.5): "MCAP file has no footer: truncated",
             cut_sql: "sqlite3 storage is truncated or damaged",
             tmp_path / "empty.bag": "the file is empty",
             tmp_path / "text.mcap": "not a ROS bag",
             tmp_path / "absent.bag": "log does not exist"}
    for path, problem in cases.items():
        with pytest.raises(DatasetError) as err:
            bagstream.open_log(path)
        assert str(err.value).startswith(f"{path}: ") and problem in str(err.value), str(err.value)
        assert "\n" not in str(err.value)


def test_a_damaged_message_names_the_message(kitti, tmp_path):
    path = tmp_path / "d.bag"
    with BagWriter(path, "ros1") as w:
        for k in range(4):
            msg = w.pointcloud2(kitti[k][:2000], 10**18 + k)
            if k == 1:
                msg.fields[0].datatype = 99
            if k == 2:
                msg.width, msg.row_step = 5000, 5000 * 16  # more points than its data holds
            w.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", 10**18 + k, msg)
    raw = bytearray(path.read_bytes())
    records = [i for i in range(len(raw)) if raw.startswith(b"op=\x02", i)]  # message data records
    raw[records[3] + 3] = 0x09  # the fourth is no message any more: the stream is damaged there
    damaged = tmp_path / "damaged.bag"
    damaged.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=r"damaged\.bag: topic /velodyne_points message 3: unreadable ROS bag"):
        bagstream.open_log(damaged)  # the index is intact; opening reads the topic once and finds the damage
    log = bagstream.open_log(path)
    problems = {}
    for k in range(4):
        try:
            bagstream.read_frame(path, log.topic, k, int(log.log_ns[k]))
        except DatasetError as exc:
            problems[k] = str(exc)
    assert sorted(problems) == [1, 2], problems
    assert all(p.startswith(f"{path}: topic /velodyne_points message {k}: ") for k, p in problems.items())
    assert "unknown PointField datatype 99" in problems[1] and "bytes" in problems[2]


def test_equal_receive_times_are_told_apart(kitti, tmp_path):
    path = tmp_path / "dup.bag"
    with BagWriter(path, "ros1") as w:
        for k in range(4):
            t = 10**18 + (k // 2) * 10**8  # messages 0, 1 and 2, 3 share a receive time
            w.write("/p", "sensor_msgs/msg/PointCloud2", t, w.pointcloud2(kitti[k][:300], t + k))
    log = bagstream.open_log(path)
    assert log.dup.tolist() == [0, 1, 0, 1]
    for k in (3, 1, 2, 0):  # any order: the cursor seeks back
        got = bagstream.read_frame(path, "/p", k, int(log.log_ns[k]), int(log.dup[k]))
        assert got.tobytes() == np.ascontiguousarray(kitti[k][:300, :3]).tobytes()


# --------------------------------------------------------------------------------------------------
# spacing


def test_thinning_by_distance_time_and_run():
    # 1 m steps with a stop of five frames at x = 2, at 10 Hz; a second run from frame 10
    x = np.array([0, 1, 2, 2, 2, 2, 2, 2, 3, 4, 0, 0.2, 0.4, 1.5], dtype=float)
    pos = np.stack([x, 0 * x, 0 * x], axis=1)
    t = np.arange(len(x)) * 0.1
    runs = np.array([0] * 10 + [1] * 4)
    assert spacing.thin_indices(runs, t, pos, 0, 0).tolist() == list(range(14))
    assert spacing.thin_indices(runs, t, pos, 0.9, 0).tolist() == [0, 1, 2, 8, 9, 10, 13]
    assert spacing.thin_indices(runs, t, pos, 0, 0.25).tolist() == [0, 3, 6, 9, 10, 13]
    assert spacing.thin_indices(runs, t, None, 0.9, 0).tolist() == list(range(14))  # no odometry: no effect
    assert spacing.thin_indices(runs, None, pos, 0.9, 0.25).tolist() == [0, 1, 2, 8, 9, 10, 13]
    spans = spacing.window_spans(pos, runs, 2)
    assert spans[0] == 2 and np.isnan(spans[9]) and spans[10] == pytest.approx(0.4)


def test_thinning_keeps_turns_on_the_spot():
    # 1 m steps, then a turn on the spot at x = 2 in 20-degree steps, then 1 m on
    x = np.array([0, 1, 2, 2, 2, 2, 2, 3], dtype=float)
    yaw = np.radians([0, 0, 0, 20, 40, 60, 80, 80])
    pos = np.stack([x, 0 * x, 0 * x], axis=1)
    rot = np.tile(np.eye(3), (len(x), 1, 1))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    runs = np.zeros(len(x), dtype=int)
    assert spacing.thin_indices(runs, None, pos, 0.9, 0).tolist() == [0, 1, 2, 7]
    assert spacing.thin_indices(runs, None, pos, 0.9, 0, rot, 30.0).tolist() == [0, 1, 2, 4, 6, 7]
    assert spacing.thin_indices(runs, None, pos, 0.9, 0, rot, 0.0).tolist() == [0, 1, 2, 7]  # 0 = off
    assert spacing.thin_indices(runs, None, pos, 0, 0, rot, 30.0).tolist() == list(range(8))  # no distance thinning
    assert spacing.turn_degrees(rot[2], rot[5]) == pytest.approx(60.0)
