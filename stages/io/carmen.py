"""CARMEN 2D laser logs: DATASET/*.log[.gz] (or DATASET is one such file), one frame per FLASER message.

FLASER n r1 .. rn x y theta odom_x odom_y odom_theta timestamp [host logger_timestamp]: x y theta is the
(corrected) laser pose, used as ground truth; odom_x odom_y odom_theta the robot's odometry (DatasetSpec.odometry).
"""
from __future__ import annotations

import gzip
import math
import zlib
from pathlib import Path

import numpy as np

from schemas.errors import DatasetError
from stages.io.spec import DatasetSpec, FrameRecord

MAX_CARMEN_READINGS = 100_000  # readings in one FLASER line
CARMEN_NO_RETURN_RANGE = 50.0  # metres; readings at or above this are "no return"
CARMEN_MAX_FRACTION = 0.98  # readings >= this fraction of the log's largest reading are "no return"


def is_carmen_log(p: Path) -> bool:
    n = p.name.lower()
    return n.endswith(".log") or n.endswith(".log.gz")


def carmen_stem(name: str) -> str:
    for suffix in (".log.gz", ".log"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def open_carmen(root: Path, logs: list[Path], name: str, sensor: dict, side: list[str]) -> DatasetSpec:
    frames, points, poses, odometry, stamps = [], [], [], [], []
    for run, path in enumerate(logs):
        scans = _parse_carmen_log(path)
        rel = path.relative_to(root).as_posix()
        for k, (pts, pose, odom, stamp) in enumerate(scans):
            frames.append(FrameRecord(source=f"{rel}#{k}", run=run))
            points.append(pts)
            poses.append(pose)
            odometry.append(odom)
            stamps.append(stamp)
    return DatasetSpec(root=root, name=name, modality="lidar", layout="carmen", frames=frames,
                       poses=np.stack(poses), timestamps=np.asarray(stamps, dtype=np.float64),
                       inline_points=points, side_files=side, sensor=sensor, odometry=np.stack(odometry))


def _carmen_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
        if path.name.lower().endswith(".gz"):
            raw = gzip.decompress(raw)
        return raw.decode("utf-8", errors="strict")
    except (OSError, EOFError, zlib.error, gzip.BadGzipFile) as e:
        raise DatasetError(f"cannot read or decompress log: {e}", where=path) from None
    except UnicodeDecodeError as e:
        raise DatasetError(f"not a text log (byte {e.start})", where=path) from None


def _planar_pose(x: float, y: float, theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


def _parse_carmen_log(path: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, float]]:
    """Each FLASER line -> (points (M,3) float32, pose 4x4, odometry pose 4x4, timestamp)."""
    raw_scans = []  # (ranges, x, y, theta, odom x y theta, timestamp)
    for lineno, line in enumerate(_carmen_text(path).splitlines(), start=1):
        tok = line.split()
        if not tok or tok[0] != "FLASER":
            continue  # comments, PARAM, ODOM, NEFF, ... carry nothing we use
        where = f"{path}:{lineno}"
        try:
            n = int(tok[1])
        except (IndexError, ValueError):
            raise DatasetError("FLASER: missing or bad reading count", where=where) from None
        if not 1 <= n <= MAX_CARMEN_READINGS:
            raise DatasetError(f"FLASER: reading count {n} out of range 1..{MAX_CARMEN_READINGS}", where=where)
        # n ranges, x y theta, odom x y theta, timestamp [host logger_timestamp]
        if not n + 9 <= len(tok) <= n + 11:
            raise DatasetError(f"FLASER: {len(tok)} fields for {n} readings (expected {n + 11})", where=where)
        try:
            vals = np.array([float(t) for t in tok[2: n + 9]], dtype=np.float64)
        except ValueError:
            raise DatasetError("FLASER: not a number", where=where) from None
        if not np.all(np.isfinite(vals)):
            raise DatasetError("FLASER: NaN or infinite value", where=where)
        raw_scans.append((vals[:n], vals[n], vals[n + 1], vals[n + 2], vals[n + 3:n + 6], float(vals[n + 6])))
    if not raw_scans:
        raise DatasetError("no FLASER laser scans in log", where=path)
    log_max = max(float(r.max()) for r, *_ in raw_scans)
    no_return = min(CARMEN_MAX_FRACTION * log_max, CARMEN_NO_RETURN_RANGE)
    out = []
    for ranges, x, y, theta, odom, stamp in raw_scans:
        n = len(ranges)
        angles = np.linspace(-math.pi / 2, math.pi / 2, n) if n > 1 else np.zeros(1)
        keep = (ranges > 0) & (ranges < no_return)
        r, a = ranges[keep], angles[keep]
        pts = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], axis=1).astype(np.float32)
        out.append((pts, _planar_pose(x, y, theta), _planar_pose(*odom), stamp))
    return out
