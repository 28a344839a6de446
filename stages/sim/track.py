"""Routes for drives that look like real ones: a real car's trajectory (KITTI odometry ground truth), or an
out-and-back route whose return runs on the other lane, so that every revisit is in the opposite direction.

A route is a dense polyline of road centre points (for the world builder) plus the sensor poses of the drive.
KITTI poses are camera-0 frames (x right, y down, z forward); the world here is z-up: X = z_cam, Y = -x_cam.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.errors import DatasetError, PipelineError

KITTI_SENSOR_HEIGHT_M = 1.73  # Velodyne HDL-64 above the road on the KITTI car
LANE_WIDTH_M = 2.0  # centre to centre; Scan Context R@1 on the reverse route falls from 0.93 at 1.2 m to 0.4-0.5 at 2 m and 0.05 at 2.4 m (3 m ground-truth radius)


@dataclass
class Route:
    """Sensor poses of a drive and the road centre lines the world is built around."""

    poses: np.ndarray  # (N, 4, 4) sensor-to-world, z up
    roads: list[np.ndarray]  # road centre polylines (M, 2), ~1 m apart
    half_widths: list[float]  # half width of each road (m)


def kitti_xy(path: Path) -> np.ndarray:
    """(K, 2) ground-plane positions of a KITTI odometry pose file (12 floats a line), z-up world."""
    try:
        values = np.loadtxt(Path(path), dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"cannot read KITTI poses ({exc})", where=path) from exc
    if values.shape[1] != 12 or len(values) < 2:
        raise DatasetError(f"expected 12 floats a line, got {values.shape}", where=path)
    t = values.reshape(-1, 3, 4)[:, :, 3]
    return np.stack([t[:, 2], -t[:, 0]], axis=1)


def _resample(xy: np.ndarray, spacing: float) -> np.ndarray:
    """Points every `spacing` metres of arc length along a polyline."""
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.r_[True, step > 1e-6]
    xy = xy[keep]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    at = np.arange(0.0, s[-1], spacing)
    return np.stack([np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])], axis=1)


def _smooth(values: np.ndarray, sigma: float) -> np.ndarray:
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(values, sigma, axis=0, mode="nearest")


def _headings(xy: np.ndarray) -> np.ndarray:
    tangent = np.gradient(_smooth(xy, 2.0), axis=0)
    return np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))


def _poses(xy: np.ndarray, yaw: np.ndarray, height: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(xy), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = xy[:, 0], xy[:, 1], height
    return poses


def _jitter(rng: np.random.Generator, n: int, sigma: float, scale: float) -> np.ndarray:
    """A slowly varying zero-mean signal of standard deviation about `scale`."""
    raw = _smooth(rng.normal(0.0, 1.0, n), sigma)
    return raw / max(float(raw.std()), 1e-9) * scale


def kitti_route(path: Path, n_frames: int, seed: int) -> Route:
    """The KITTI trajectory resampled to n_frames at equal arc-length steps, driven on the right lane's
    centre with a little weave (+-0.3 m) and heading jitter (+-1.5 deg); the road follows the trajectory."""
    n_frames = int(n_frames)
    if n_frames < 2:
        raise PipelineError(f"need at least 2 frames, got {n_frames}", where="n_frames")
    rng = np.random.default_rng([int(seed), 0x4B17])
    raw = kitti_xy(path)
    road = _resample(raw, 1.0)
    road = _smooth(road, 1.5)
    length = float(np.linalg.norm(np.diff(road, axis=0), axis=1).sum())
    s = np.linspace(0.0, length * 0.999, n_frames)
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(road, axis=0), axis=1))]
    xy = np.stack([np.interp(s, cum, road[:, 0]), np.interp(s, cum, road[:, 1])], axis=1)
    heading = np.interp(s, cum, _headings(road))
    weave = _jitter(rng, n_frames, 6.0, 0.3)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)  # left of the driving direction
    xy = xy + normal * weave[:, None]  # the KITTI car drives the recorded line (its lane), weaving a little
    yaw = heading + np.deg2rad(1.5) * _jitter(rng, n_frames, 4.0, 1.0)
    return Route(_poses(xy, yaw, KITTI_SENSOR_HEIGHT_M), [road], [float(rng.uniform(5.5, 7.0))])


def _street_walk(rng: np.random.Generator, length_m: float) -> np.ndarray:
    """A self-avoiding walk of straight streets (40-160 m) joined by ~90 degree turns, corners rounded."""
    pts = [np.zeros(2)]
    heading = float(rng.uniform(0, 2 * math.pi))
    total = 0.0
    for _ in range(10_000):
        if total >= length_m:
            break
        run = float(rng.uniform(40.0, 160.0))
        for turn in rng.permutation([math.pi / 2, -math.pi / 2, 0.0]) if len(pts) > 1 else [0.0]:
            h = heading + turn + float(rng.normal(0, 0.08))
            steps = np.arange(1, int(run) + 1)[:, None]
            seg = pts[-1] + steps * np.array([math.cos(h), math.sin(h)])
            earlier = np.array(pts[:-60]) if len(pts) > 60 else np.zeros((0, 2))
            if len(earlier) == 0 or np.min(np.linalg.norm(seg[:, None] - earlier[None], axis=2)) > 35.0:
                pts.extend(seg)
                heading, total = h, total + run
                break
        else:
            heading += math.pi / 2  # boxed in: try another direction next time
    xy = np.array(pts)
    return _resample(_smooth(xy, 4.0), 1.0)


def reverse_route(n_frames: int, seed: int, spacing_m: float = 1.0) -> Route:
    """Out along a street walk on the right lane, a U-turn, and back on the other lane: every frame of the
    return revisits the outbound leg from the opposite heading, one lane (LANE_WIDTH_M) across."""
    n_frames = int(n_frames)
    if n_frames < 4:
        raise PipelineError(f"need at least 4 frames, got {n_frames}", where="n_frames")
    rng = np.random.default_rng([int(seed), 0x2E7E])
    out_n = n_frames // 2
    road = _street_walk(rng, out_n * spacing_m + 5.0)
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(road, axis=0), axis=1))]
    heading_road = _headings(road)

    def leg(n: int, sign: float, phase: float) -> tuple[np.ndarray, np.ndarray]:
        step = spacing_m * np.clip(1 + 0.1 * _jitter(rng, n, 5.0, 1.0), 0.8, 1.2)
        s = phase + np.r_[0.0, np.cumsum(step[:-1])]
        if sign < 0:  # back from where the outbound leg turned
            s = turn_at - s
        s = np.clip(s, 0.0, cum[-1])
        xy = np.stack([np.interp(s, cum, road[:, 0]), np.interp(s, cum, road[:, 1])], axis=1)
        h = np.interp(s, cum, heading_road) + (0.0 if sign > 0 else math.pi)
        right = np.stack([np.sin(h), -np.cos(h)], axis=1)  # right of the driving direction
        offset = LANE_WIDTH_M / 2 + _jitter(rng, n, 6.0, 0.2)
        yaw = h + np.deg2rad(1.5) * _jitter(rng, n, 4.0, 1.0)
        return xy + right * offset[:, None], yaw

    turn_at = 0.0
    xy_out, yaw_out = leg(out_n, 1.0, 0.0)
    turn_at = float(cum[np.argmin(np.linalg.norm(road - xy_out[-1], axis=1))])
    xy_back, yaw_back = leg(n_frames - out_n, -1.0, float(rng.uniform(0.0, spacing_m)))
    poses = _poses(np.concatenate([xy_out, xy_back]), np.concatenate([yaw_out, yaw_back]), KITTI_SENSOR_HEIGHT_M)
    return Route(poses, [road], [float(rng.uniform(5.5, 6.5))])
