"""Text side files: KITTI-format pose files (poses.txt, poses/NN.txt) and timestamps, checked line by line."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from schemas.errors import DatasetError


def text_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise DatasetError("not a UTF-8 text file", where=path) from None
    except OSError as e:
        raise DatasetError(f"cannot read: {e.strerror}", where=path) from None


def _data_lines(path: Path):
    """(line number, text) of non-blank, non-comment lines."""
    for lineno, line in enumerate(text_lines(path), start=1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield lineno, s


def parse_floats(text: str, count: int, path: Path, lineno: int) -> np.ndarray:
    parts = text.replace(",", " ").split()
    if len(parts) != count:
        raise DatasetError(f"expected {count} numbers, found {len(parts)}", where=f"{path}:{lineno}")
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise DatasetError("not a number", where=f"{path}:{lineno}") from None
    if not np.all(np.isfinite(vals)):
        raise DatasetError("NaN or infinite value", where=f"{path}:{lineno}")
    return vals


def rigid_4x4(vals12: np.ndarray, path: Path, lineno: int) -> np.ndarray:
    t = np.eye(4)
    t[:3, :4] = vals12.reshape(3, 4)
    r = t[:3, :3]
    if not (np.allclose(r.T @ r, np.eye(3), atol=1e-2) and np.linalg.det(r) > 0):
        raise DatasetError("the 3x3 part is not a rotation (expected 3x4 row-major [R|t])",
                           where=f"{path}:{lineno}")
    return t


def read_pose_file(path: Path) -> np.ndarray:
    """(N, 4, 4) float64 poses of a KITTI-format file: 12 numbers a line (3x4 row-major [R|t]); blank and
    `#` lines skipped. Raises DatasetError naming the file and line."""
    poses = [rigid_4x4(parse_floats(s, 12, path, n), path, n) for n, s in _data_lines(Path(path))]
    return np.stack(poses).astype(np.float64) if poses else np.zeros((0, 4, 4))


def read_pose_lines(path: Path, expected: int) -> np.ndarray:
    poses = read_pose_file(path)
    if len(poses) != expected:
        raise DatasetError(f"{len(poses)} poses for {expected} frames", where=path)
    return poses


def read_timestamps(path: Path, expected: int) -> np.ndarray:
    ts = [parse_floats(s, 1, path, n)[0] for n, s in _data_lines(path)]
    if len(ts) != expected:
        raise DatasetError(f"{len(ts)} timestamps for {expected} frames", where=path)
    return np.asarray(ts, dtype=np.float64)
