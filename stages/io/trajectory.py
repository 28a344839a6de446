"""Trajectory files for SLAM and evaluation tools (evo, KITTI devkit, TUM scripts).

KITTI: one line per frame, the 12 numbers of the 3x4 row-major [R|t] sensor-to-world pose.
TUM:   one line per frame, `timestamp tx ty tz qx qy qz qw` (seconds; quaternion of R, qw >= 0).
Both are written in the first frame's coordinates (frame 0 = identity), whatever frame the poses
came in."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.geometry.se3 import invert_se3, rotation_to_quaternion
from stages.io.atomic import atomic_write


def in_first_frame(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    return invert_se3(poses[0])[None] @ poses if len(poses) else poses


def _write_lines(path: Path, lines: list[str]) -> None:
    def write(tmp: Path) -> None:
        tmp.write_text("".join(line + "\n" for line in lines))

    atomic_write(Path(path), write)


def write_kitti(path: Path, poses: np.ndarray) -> None:
    rows = in_first_frame(poses)[:, :3, :4].reshape(-1, 12)
    _write_lines(path, [" ".join(f"{v:.9g}" for v in row) for row in rows])


def write_tum(path: Path, poses: np.ndarray, timestamps: np.ndarray) -> None:
    poses = in_first_frame(poses)
    q = rotation_to_quaternion(poses[:, :3, :3]) if len(poses) else np.zeros((0, 4))
    t = poses[:, :3, 3]
    _write_lines(path, [f"{float(s):.6f} " + " ".join(f"{v:.9g}" for v in (*t[i], *q[i]))
                        for i, s in enumerate(np.asarray(timestamps, dtype=np.float64))])


def frame_times(timestamps: np.ndarray | None, n: int) -> np.ndarray:
    """The frames' timestamps (seconds); unknown ones (None / NaN, or no timestamps at all) become the
    frame index, so a TUM file is always strictly ordered."""
    if timestamps is None:
        return np.arange(n, dtype=np.float64)
    ts = np.array([np.nan if v is None else v for v in timestamps], dtype=np.float64)
    if np.isnan(ts).any():
        return np.arange(n, dtype=np.float64)
    return ts
