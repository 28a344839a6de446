"""Decoders of the ROS messages a bag's frames and odometry come in (pure functions of decoded messages).

A decoder takes the message object rosbags deserialised and returns what `load_frame` returns for the
other layouts: a LiDAR frame as finite (M, 3) float32 points in the sensor frame, a panorama as
(H, W, 3) uint8 RGB. Problems raise ValueError with a short reason; the bag reader adds the file, the
topic and the message index.
"""
from __future__ import annotations

import math
import struct

import numpy as np

from stages.io.images import encoded_image_size

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
LASERSCAN = "sensor_msgs/msg/LaserScan"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
ODOMETRY = "nav_msgs/msg/Odometry"
# message type -> the modality its frames give
SENSOR_TYPES = {POINTCLOUD2: "lidar", LASERSCAN: "lidar", IMAGE: "panorama", COMPRESSED_IMAGE: "panorama"}
TYPE_ALIASES = {"sensor_msgs/PointCloud2": POINTCLOUD2, "sensor_msgs/LaserScan": LASERSCAN,
                "sensor_msgs/Image": IMAGE, "sensor_msgs/CompressedImage": COMPRESSED_IMAGE,
                "nav_msgs/Odometry": ODOMETRY}

MAX_POINTS = 20_000_000  # per frame, as for the files of the other layouts
MAX_PIXELS = 100_000_000
# sensor_msgs/PointField datatypes
_POINTFIELD = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_IMAGE_CHANNELS = {"rgb8": (3, "rgb"), "bgr8": (3, "bgr"), "rgba8": (4, "rgb"), "bgra8": (4, "bgr"),
                   "mono8": (1, "mono"), "8uc1": (1, "mono"), "8uc3": (3, "bgr"), "8uc4": (4, "bgr")}


def normal_type(msgtype: str | None) -> str:
    """'sensor_msgs/PointCloud2' (ROS 1 spelling) and 'sensor_msgs/msg/PointCloud2' are one type."""
    return TYPE_ALIASES.get(msgtype or "", msgtype or "")


def header_stamp_ns(raw: bytes | memoryview, ros1: bool) -> int:
    """The std_msgs/Header stamp (ns) at the start of a serialised message, read without decoding it.

    ROS 1: uint32 seq, uint32 sec, uint32 nsec, little endian. ROS 2 (CDR): a 4-byte encapsulation header
    (its second byte odd = little endian), then int32 sec, uint32 nanosec."""
    if ros1:
        if len(raw) < 12:
            raise ValueError("message shorter than its header")
        sec, nsec = struct.unpack_from("<II", raw, 4)
    else:
        if len(raw) < 12:
            raise ValueError("message shorter than its header")
        order = "<" if raw[1] & 1 else ">"
        sec, nsec = struct.unpack_from(order + "iI", raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


# --------------------------------------------------------------------------------------------------
# LiDAR


def pointcloud2_xyz(msg) -> np.ndarray:
    """x, y, z of a sensor_msgs/PointCloud2, any field layout: offsets, point_step, padding inside a
    point and at the end of a row, float32 or float64 (or integer) coordinates, either byte order,
    organised (height > 1) or not. Non-finite points (an organised cloud's no-returns) are dropped."""
    height, width = int(msg.height), int(msg.width)
    step, row_step = int(msg.point_step), int(msg.row_step)
    count = height * width
    if count > MAX_POINTS:
        raise ValueError(f"{height}x{width} points, over the limit of {MAX_POINTS} per frame")
    fields = {f.name: f for f in msg.fields}
    missing = [a for a in "xyz" if a not in fields]
    if missing:
        have = ", ".join(fields) or "none"
        raise ValueError(f"PointCloud2 has no field {', '.join(missing)} (fields: {have})")
    order = ">" if msg.is_bigendian else "<"
    formats, offsets = [], []
    for axis in "xyz":
        f = fields[axis]
        if int(f.datatype) not in _POINTFIELD:
            raise ValueError(f"field {axis}: unknown PointField datatype {f.datatype}")
        fmt = np.dtype(order + _POINTFIELD[int(f.datatype)])
        if int(f.offset) + fmt.itemsize > step:
            raise ValueError(f"field {axis} at offset {f.offset} does not fit point_step {step}")
        formats.append(fmt)
        offsets.append(int(f.offset))
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if count == 0:
        return np.zeros((0, 3), dtype=np.float32)
    if row_step < width * step:
        raise ValueError(f"row_step {row_step} is shorter than width {width} x point_step {step}")
    need = (height - 1) * row_step + width * step
    if len(data) < need:
        raise ValueError(f"data holds {len(data)} bytes, {need} needed for {height}x{width} points")
    dtype = np.dtype({"names": ["x", "y", "z"], "formats": formats, "offsets": offsets, "itemsize": step})
    if height == 1 or row_step == width * step:
        rec = np.ndarray((count,), dtype=dtype, buffer=data)
    else:  # padding at the end of each row: one strided view, no copy
        rec = np.ndarray((height, width), dtype=dtype, buffer=data, strides=(row_step, step)).reshape(-1)
    if all(f == np.dtype("<f4") for f in formats):
        xyz = np.empty((count, 3), dtype=np.float32)
        xyz[:, 0], xyz[:, 1], xyz[:, 2] = rec["x"], rec["y"], rec["z"]
    else:
        wide = np.stack([rec["x"].astype(np.float64), rec["y"].astype(np.float64),
                         rec["z"].astype(np.float64)], axis=1)
        with np.errstate(over="ignore", invalid="ignore"):
            xyz = wide.astype(np.float32)
        big = np.isfinite(wide).all(axis=1) & ~np.isfinite(xyz).all(axis=1)
        if big.any():
            raise ValueError(f"{int(big.sum())} point(s) beyond the float32 range")
    finite = np.isfinite(xyz).all(axis=1)
    return xyz if finite.all() else np.ascontiguousarray(xyz[finite])


def laserscan_xyz(msg) -> np.ndarray:
    """sensor_msgs/LaserScan -> (M, 3) float32 points in the scan plane (z = 0). Beam i points at
    angle_min + i * angle_increment, any field of view; ranges outside [range_min, range_max] or not
    finite are no returns and dropped."""
    ranges = np.asarray(msg.ranges, dtype=np.float64).reshape(-1)
    if len(ranges) > MAX_POINTS:
        raise ValueError(f"{len(ranges)} ranges, over the limit of {MAX_POINTS}")
    a0, step = float(msg.angle_min), float(msg.angle_increment)
    lo, hi = float(msg.range_min), float(msg.range_max)
    if not (math.isfinite(a0) and math.isfinite(step)):
        raise ValueError("angle_min or angle_increment is not finite")
    if len(ranges) > 1 and step == 0.0:
        raise ValueError("angle_increment is 0 for a scan of several beams")
    angles = a0 + step * np.arange(len(ranges), dtype=np.float64)
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(ranges) & (ranges >= lo) & (ranges <= hi) & (ranges > 0)
    r, a = ranges[keep], angles[keep]
    return np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], axis=1).astype(np.float32)


# --------------------------------------------------------------------------------------------------
# panoramas


def _check_panorama(w: int, h: int) -> None:
    if w * h > MAX_PIXELS:
        raise ValueError(f"image of {w}x{h} pixels is over the limit of {MAX_PIXELS}")
    if w <= h:
        raise ValueError(f"image is {w}x{h}: an equirectangular panorama must be wider than tall")


def image_rgb(msg) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8, 8UC1/3/4; rows may be padded to `step`)
    -> (H, W, 3) uint8 RGB."""
    enc = str(msg.encoding).lower()
    if enc not in _IMAGE_CHANNELS:
        raise ValueError(f"image encoding {msg.encoding!r} is not supported "
                         f"(use one of {', '.join(sorted(_IMAGE_CHANNELS))})")
    channels, order = _IMAGE_CHANNELS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    _check_panorama(w, h)
    if step < w * channels:
        raise ValueError(f"step {step} is shorter than width {w} x {channels} channels")
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if len(data) < h * step:
        raise ValueError(f"data holds {len(data)} bytes, {h * step} needed for {w}x{h} at step {step}")
    img = np.ndarray((h, w, channels), dtype=np.uint8, buffer=data, strides=(step, channels, 1))
    if order == "mono":
        return np.ascontiguousarray(np.repeat(img, 3, axis=2))
    rgb = img[:, :, :3] if order == "rgb" else img[:, :, 2::-1]
    return np.ascontiguousarray(rgb)


def compressed_rgb(msg) -> np.ndarray:
    """sensor_msgs/CompressedImage (JPEG or PNG) -> (H, W, 3) uint8 RGB."""
    import cv2

    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    size = encoded_image_size(bytes(data[:65536]))
    if size is not None:
        _check_panorama(*size)
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if len(data) else None
    if bgr is None or bgr.ndim != 3 or bgr.size == 0:
        raise ValueError(f"undecodable compressed image (format {msg.format!r})")
    _check_panorama(bgr.shape[1], bgr.shape[0])
    return np.ascontiguousarray(bgr[:, :, ::-1])



DECODERS = {POINTCLOUD2: pointcloud2_xyz, LASERSCAN: laserscan_xyz, IMAGE: image_rgb,
            COMPRESSED_IMAGE: compressed_rgb}


# --------------------------------------------------------------------------------------------------
# odometry


def odometry_pose(msg) -> np.ndarray:
    """nav_msgs/Odometry -> (7,) float64 x, y, z, qx, qy, qz, qw (the child frame in the odometry
    frame); the quaternion normalised."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    out = np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)
    if not np.all(np.isfinite(out)):
        raise ValueError("odometry pose is not finite")
    norm = float(np.linalg.norm(out[3:]))
    if norm < 1e-6:
        raise ValueError("odometry orientation is a zero quaternion")
    out[3:] /= norm
    return out


def interpolate_poses(stamps: np.ndarray, poses7: np.ndarray, at: np.ndarray) -> np.ndarray:
    """(len(at), 4, 4) poses at times `at`: positions interpolated linearly, rotations by slerp between
    the odometry messages around each time; before the first / after the last message, that message."""
    from scipy.spatial.transform import Rotation, Slerp

    order = np.argsort(stamps, kind="stable")
    t, p = np.asarray(stamps, dtype=np.float64)[order], poses7[order]
    t, first = np.unique(t, return_index=True)  # one pose per time: the first message with it
    p = p[first]
    at = np.clip(np.asarray(at, dtype=np.float64), t[0], t[-1])
    out = np.tile(np.eye(4), (len(at), 1, 1))
    for axis in range(3):
        out[:, axis, 3] = np.interp(at, t, p[:, axis])
    rot = Rotation.from_quat(p[:, 3:])
    out[:, :3, :3] = (Slerp(t, rot)(at) if len(t) > 1 else Rotation.from_quat(np.repeat(p[:, 3:], len(at), 0))
                      ).as_matrix()
    return out
