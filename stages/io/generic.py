"""The generic layout: DATASET/[dataset.toml] scans/*.bin|npy|pcd|ply or images/*.png|jpg, [poses.txt],
[timestamps.txt], [odometry.txt] (the sensor's own odometry, KITTI format like poses.txt, not ground truth);
run subfolders hold several runs of one place."""
from __future__ import annotations

import logging
from pathlib import Path

from schemas.errors import DatasetError
from stages.io.spec import IMAGE_SUFFIXES, SCAN_SUFFIXES, TOML_NAME, DatasetSpec, FrameRecord
from stages.io.textfiles import read_pose_lines, read_timestamps

log = logging.getLogger(__name__)


def open_generic(root: Path, name: str, modality: str | None, table: dict, sensor: dict,
                  side: list[str]) -> DatasetSpec:
    toml_path = root / TOML_NAME
    scans_dir = root / table.get("scans", "scans")
    images_dir = root / table.get("images", "images")
    if modality is None:
        has_scans, has_images = scans_dir.is_dir(), images_dir.is_dir()
        if has_scans and has_images:
            raise DatasetError(
                "both scans/ and images/ exist: set [dataset] modality = \"lidar\" or \"panorama\" in "
                f"{TOML_NAME}", where=root)
        if not (has_scans or has_images):
            missing = table.get("scans") or table.get("images") or "scans/ or images/"
            raise DatasetError(f"frame folder {missing} not found", where=root)
        modality = "lidar" if has_scans else "panorama"
    frame_dir, suffixes = (scans_dir, SCAN_SUFFIXES) if modality == "lidar" else (images_dir, IMAGE_SUFFIXES)
    if not frame_dir.is_dir():
        raise DatasetError(f"modality {modality!r} needs the frame folder {frame_dir.name}/", where=frame_dir)
    frames = _list_generic_frames(root, frame_dir, suffixes)
    n = len(frames)

    poses = _optional_side_file(root, table, "poses", read_pose_lines, n, side, toml_path)
    timestamps = _optional_side_file(root, table, "timestamps", read_timestamps, n, side, toml_path)
    odometry = _optional_side_file(root, table, "odometry", read_pose_lines, n, side, toml_path)
    return DatasetSpec(root=root, name=name, modality=modality, layout="generic", frames=frames,
                       poses=poses, timestamps=timestamps, inline_points=None, side_files=side,
                       sensor=sensor, odometry=odometry)


def _optional_side_file(root: Path, table: dict, key: str, read, n: int, side: list[str], toml_path: Path):
    """poses.txt / timestamps.txt (or the path dataset.toml names): read when present; named but absent is
    an error; absent and unnamed is None."""
    rel = table.get(key, f"{key}.txt")
    path = root / rel
    if path.is_file():
        side.append(rel)
        return read(path, expected=n)
    if key in table:
        raise DatasetError(f"dataset.{key} = {rel!r}: file not found", where=toml_path)
    return None


def _list_generic_frames(root: Path, frame_dir: Path, suffixes: tuple[str, ...]) -> list[FrameRecord]:
    children = sorted(p for p in frame_dir.iterdir() if not p.name.startswith("."))
    files = [p for p in children if p.is_file()]
    run_dirs = [p for p in children if p.is_dir()]
    frame_files = [p for p in files if p.suffix.lower() in suffixes]
    if frame_files and run_dirs:
        raise DatasetError("mixes frame files and run subfolders; put every run in its own subfolder",
                           where=frame_dir)
    groups = [_frame_files(d, suffixes) for d in run_dirs] if run_dirs else [_frame_files(frame_dir, suffixes)]
    frames = []
    for run, paths in enumerate(groups):
        for p in paths:
            frames.append(FrameRecord(source=p.relative_to(root).as_posix(), run=run))
    return frames


def _frame_files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    frames = [p for p in files if p.suffix.lower() in suffixes]
    if not frames:
        seen = sorted({p.suffix or p.name for p in files})
        detail = f"; found only {', '.join(seen[:6])}" if seen else ""
        raise DatasetError(f"no frame files ({', '.join(suffixes)}){detail}", where=folder)
    ignored = len(files) - len(frames)
    if ignored:
        log.warning("%s: ignoring %d file(s) that are not %s", folder, ignored, "/".join(suffixes))
    return frames
