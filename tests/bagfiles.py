"""Write real sensor data as ROS bags with rosbags' own writers (tests and bench/bench_rosbag.py).

`BagWriter(path, kind)` with kind "ros1" (a .bag file), "sqlite3" or "mcap" (ROS 2 bag folders);
`bare_mcap(folder)` moves the .mcap out of its folder. Message builders take plain arrays.
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

KINDS = ("ros1", "sqlite3", "mcap")


class BagWriter:
    def __init__(self, path: Path, kind: str):
        from rosbags.typesys import Stores, get_typestore

        self.kind = kind
        self.ros1 = kind == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            from rosbags.rosbag1 import Writer

            self.writer = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.SQLITE3 if kind == "sqlite3" else StoragePlugin.MCAP
            self.writer = Writer(path, version=9, storage_plugin=plugin)
        self.conns: dict[str, object] = {}
        self.seq = 0

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()
        return False

    def T(self, name: str):
        return self.ts.types[name]

    def header(self, stamp_ns: int, frame: str):
        H, Time = self.T("std_msgs/msg/Header"), self.T("builtin_interfaces/msg/Time")
        stamp = Time(sec=int(stamp_ns // 10**9), nanosec=int(stamp_ns % 10**9))
        self.seq += 1
        return H(seq=self.seq, stamp=stamp, frame_id=frame) if self.ros1 else H(stamp=stamp, frame_id=frame)

    def write(self, topic: str, msgtype: str, log_ns: int, msg) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        raw = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
        self.writer.write(self.conns[topic], int(log_ns), raw)

    # ---- builders ---------------------------------------------------------------------------------
    def pointcloud2(self, xyzi: np.ndarray, stamp_ns: int, *, dtype="<f4", pad: int = 0, height: int = 1,
                    row_pad: int = 0, intensity: bool = True, big_endian: bool = False, order=("x", "y", "z")):
        """A PointCloud2 of (M, 3|4) points: coordinate dtype f4 or f8, `pad` bytes after z, optional
        intensity, fields in `order`, `height` rows (organised) with `row_pad` bytes after each row."""
        PF = self.T("sensor_msgs/msg/PointField")
        pts = np.asarray(xyzi)
        m = len(pts)
        dt = np.dtype(dtype).newbyteorder(">" if big_endian else "<")
        code = {4: 7, 8: 8}[dt.itemsize]
        names, formats, offsets, fields, off = [], [], [], [], 0
        for name in order:
            names.append(name), formats.append(dt), offsets.append(off)
            fields.append(PF(name=name, offset=off, datatype=code, count=1))
            off += dt.itemsize
        off += pad
        if intensity:
            idt = np.dtype(">f4" if big_endian else "<f4")
            names.append("intensity"), formats.append(idt), offsets.append(off)
            fields.append(PF(name="intensity", offset=off, datatype=7, count=1))
            off += 4
        step = off
        rec = np.zeros(m, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets,
                                          "itemsize": step}))
        for k, name in enumerate(("x", "y", "z")):
            rec[name] = pts[:, k]
        if intensity:
            rec["intensity"] = pts[:, 3] if pts.shape[1] > 3 else 0
        if m % height:
            raise ValueError("points must fill the rows")
        width = m // height
        rows = rec.view(np.uint8).reshape(height, width * step)
        data = np.concatenate([rows, np.zeros((height, row_pad), np.uint8)], axis=1).reshape(-1)
        return self.T("sensor_msgs/msg/PointCloud2")(
            header=self.header(stamp_ns, "velodyne"), height=height, width=width, fields=fields,
            is_bigendian=big_endian, point_step=step, row_step=width * step + row_pad, data=data,
            is_dense=bool(np.isfinite(pts[:, :3]).all()))

    def laserscan(self, ranges: np.ndarray, stamp_ns: int, angle_min: float, angle_increment: float,
                  range_min: float, range_max: float):
        return self.T("sensor_msgs/msg/LaserScan")(
            header=self.header(stamp_ns, "laser"), angle_min=angle_min,
            angle_max=angle_min + angle_increment * (len(ranges) - 1), angle_increment=angle_increment,
            time_increment=0.0, scan_time=0.0, range_min=range_min, range_max=range_max,
            ranges=np.asarray(ranges, dtype=np.float32), intensities=np.zeros(0, dtype=np.float32))

    def odometry(self, x: float, y: float, yaw: float, stamp_ns: int, z: float = 0.0):
        g = self.T
        pose = g("geometry_msgs/msg/Pose")(
            position=g("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=float(z)),
            orientation=g("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        twist = g("geometry_msgs/msg/Twist")(linear=g("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=0.0),
                                             angular=g("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=0.0))
        return g("nav_msgs/msg/Odometry")(
            header=self.header(stamp_ns, "odom"), child_frame_id="base_link",
            pose=g("geometry_msgs/msg/PoseWithCovariance")(pose=pose, covariance=np.zeros(36)),
            twist=g("geometry_msgs/msg/TwistWithCovariance")(twist=twist, covariance=np.zeros(36)))

    def image(self, rgb: np.ndarray, stamp_ns: int, encoding: str = "rgb8", row_pad: int = 0):
        h, w, _ = rgb.shape
        px = rgb[:, :, ::-1] if encoding == "bgr8" else rgb
        rows = np.ascontiguousarray(px, dtype=np.uint8).reshape(h, w * 3)
        data = np.concatenate([rows, np.zeros((h, row_pad), np.uint8)], axis=1).reshape(-1)
        return self.T("sensor_msgs/msg/Image")(header=self.header(stamp_ns, "camera"), height=h, width=w,
                                               encoding=encoding, is_bigendian=0, step=w * 3 + row_pad, data=data)

    def compressed(self, rgb: np.ndarray, stamp_ns: int, fmt: str = "png"):
        import cv2

        ok, buf = cv2.imencode("." + fmt, np.ascontiguousarray(rgb[:, :, ::-1]))
        assert ok
        return self.T("sensor_msgs/msg/CompressedImage")(header=self.header(stamp_ns, "camera"), format=fmt,
                                                         data=buf.reshape(-1))

    def string(self, text: str):
        return self.T("std_msgs/msg/String")(data=text)


def bare_mcap(folder: Path) -> Path:
    """Move a ROS 2 MCAP bag's .mcap file out of its folder (a bare .mcap, no metadata.yaml)."""
    mcap = next(Path(folder).glob("*.mcap"))
    target = Path(folder).parent / (Path(folder).name + ".mcap")
    shutil.move(str(mcap), target)
    shutil.rmtree(folder)
    return target


def kitti_clouds(folder: Path) -> list[np.ndarray]:
    return [np.fromfile(p, dtype="<f4").reshape(-1, 4) for p in sorted(Path(folder).glob("*.bin"))]


def write_kitti_bag(path: Path, kind: str, clouds, topic: str = "/velodyne_points", t0_ns: int = 10**18,
                    period_ns: int = 100_000_000, **layout) -> Path:
    """Each (M, 4) KITTI cloud as a PointCloud2 message, `period_ns` apart; returns the log path."""
    with BagWriter(path, kind) as w:
        for k, pts in enumerate(clouds):
            t = t0_ns + k * period_ns
            w.write(topic, "sensor_msgs/msg/PointCloud2", t, w.pointcloud2(pts, t, **layout))
    return path
