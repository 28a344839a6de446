"""The KITTI odometry layout: DATASET/sequences/NN/velodyne/*.bin, [DATASET/poses/NN.txt], sequences/NN/calib.txt."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from schemas.errors import DatasetError
from stages.io.spec import DatasetSpec, FrameRecord
from stages.io.textfiles import parse_floats, read_pose_lines, read_timestamps, rigid_4x4, text_lines

log = logging.getLogger(__name__)


def open_kitti(root: Path, name: str, sensor: dict, side: list[str]) -> DatasetSpec:
    seq_root = root / "sequences"
    seqs = sorted(p for p in seq_root.iterdir() if p.is_dir() and (p / "velodyne").is_dir())
    if not seqs:
        raise DatasetError("no sequences/NN/velodyne/ folder found", where=seq_root)
    frames: list[FrameRecord] = []
    pose_blocks: list[np.ndarray | None] = []
    time_blocks: list[np.ndarray | None] = []
    for run, seq in enumerate(seqs):
        bins = sorted(p for p in (seq / "velodyne").iterdir() if p.is_file() and p.suffix.lower() == ".bin")
        if not bins:
            raise DatasetError("no .bin scans", where=seq / "velodyne")
        for p in bins:
            frames.append(FrameRecord(source=p.relative_to(root).as_posix(), run=run))
        pose_path = root / "poses" / f"{seq.name}.txt"
        if pose_path.is_file():
            calib_path = seq / "calib.txt"
            if not calib_path.is_file():
                raise DatasetError("missing: needed to turn camera poses into LiDAR poses", where=calib_path)
            tr = _read_kitti_tr(calib_path)
            cam = read_pose_lines(pose_path, expected=len(bins))
            # camera-0 poses -> LiDAR poses: P_lidar = inv(Tr) @ P_cam @ Tr
            pose_blocks.append(np.linalg.inv(tr) @ cam @ tr)
            side += [pose_path.relative_to(root).as_posix(), calib_path.relative_to(root).as_posix()]
        else:
            pose_blocks.append(None)
        times_path = seq / "times.txt"
        if times_path.is_file():
            time_blocks.append(read_timestamps(times_path, expected=len(bins)))
            side.append(times_path.relative_to(root).as_posix())
        else:
            time_blocks.append(None)
    poses = _concat_or_none(pose_blocks, "poses", root)
    timestamps = _concat_or_none(time_blocks, "times.txt", root)
    return DatasetSpec(root=root, name=name, modality="lidar", layout="kitti", frames=frames, poses=poses,
                       timestamps=timestamps, inline_points=None, side_files=side, sensor=sensor)


def _concat_or_none(blocks: list, what: str, root: Path):
    if all(b is None for b in blocks):
        return None
    if any(b is None for b in blocks):
        log.warning("%s: some sequences have no %s; using none", root, what)
        return None
    return np.concatenate(blocks, axis=0)


def _read_kitti_tr(path: Path) -> np.ndarray:
    for lineno, line in enumerate(text_lines(path), start=1):
        key, _, rest = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            vals = parse_floats(rest, 12, path, lineno)
            return rigid_4x4(vals, path, lineno)
    raise DatasetError("no 'Tr:' line (Velodyne-to-camera-0, 12 floats)", where=path)
