"""Dataset readers: find the frames of a dataset, validate its side files, load one frame.

Three layouts are read in place (see DESIGN.md, "Dataset layout"):
  generic  DATASET/[dataset.toml] scans/*.bin|npy|pcd|ply or images/*.png|jpg, [poses.txt], [timestamps.txt]
  kitti    DATASET/sequences/NN/velodyne/*.bin, [DATASET/poses/NN.txt], sequences/NN/calib.txt
  carmen   DATASET/*.log[.gz] (or DATASET is one such file), FLASER messages
  rosbag   a ROS 1 .bag, a ROS 2 bag folder (metadata.yaml + .db3 | .mcap) or a bare .mcap: one topic

Every problem a user can cause is raised as DatasetError naming the file (and line / key).
Frame files are only stat'ed by open_dataset; their content is checked by load_frame.
"""
from __future__ import annotations

import difflib
import os
import tomllib
from pathlib import Path

import numpy as np

from schemas.errors import DatasetError
from stages.io.carmen import carmen_stem, is_carmen_log, open_carmen
from stages.io.clouds import read_cloud
from stages.io.generic import open_generic
from stages.io.images import read_image
from stages.io.kitti import open_kitti
from stages.io.rosbag import bag_manifest, is_bag_path, load_bag_frame, open_rosbag
from stages.io.spec import MODALITIES, TOML_NAME, DatasetSpec, FrameRecord

TOML_TABLES = ("dataset", "sensor")
TOML_DATASET_KEYS = ("name", "modality", "scans", "images", "poses", "timestamps", "odometry")
TOML_PATH_KEYS = ("scans", "images", "poses", "timestamps", "odometry")

__all__ = ["DatasetSpec", "FrameRecord", "input_manifest", "load_frame", "open_dataset"]


# --------------------------------------------------------------------------------------------------
# public API


def open_dataset(root: Path, topic: str = "", odom_topic: str = "") -> DatasetSpec:
    """Detect the layout of `root`, list its frames in time order, read poses / timestamps if present.
    `topic` / `odom_topic` choose the topics of a ROS bag (empty: its only sensor / odometry topic)."""
    root = Path(root)
    if not root.exists():
        raise DatasetError("dataset path does not exist", where=root)
    if is_bag_path(root):
        return open_rosbag(root, topic, odom_topic)
    if topic or odom_topic:
        raise DatasetError("--topic / --odom-topic (ingest.topic, ingest.odom_topic) apply to ROS bags only",
                           where=root)
    if root.is_file():
        if is_carmen_log(root):
            return open_carmen(root.parent, [root], carmen_stem(root.name), {}, [])
        raise DatasetError(
            "a dataset must be a folder (or a CARMEN .log / .log.gz file, a ROS .bag / .mcap / .db3)",
            where=root)
    try:
        entries = sorted(p for p in root.iterdir() if not p.name.startswith("."))
    except OSError as e:
        raise DatasetError(f"cannot list dataset folder: {e.strerror}", where=root) from None
    if not entries:
        raise DatasetError("dataset folder is empty", where=root)

    toml = _read_toml(root)
    dataset_table = toml.get("dataset", {})
    sensor = toml.get("sensor", {})
    side = [TOML_NAME] if (root / TOML_NAME).is_file() else []
    name = dataset_table.get("name", root.resolve().name)
    modality = dataset_table.get("modality")

    explicit_generic = any(k in dataset_table for k in TOML_PATH_KEYS)
    if explicit_generic or (root / "scans").is_dir() or (root / "images").is_dir():
        return open_generic(root, name, modality, dataset_table, sensor, side)
    if (root / "sequences").is_dir():
        _require_lidar(modality, "kitti", root / TOML_NAME)
        return open_kitti(root, name, sensor, side)
    logs = [p for p in entries if p.is_file() and is_carmen_log(p)]
    if logs:
        _require_lidar(modality, "carmen", root / TOML_NAME)
        return open_carmen(root, logs, name, sensor, side)
    found = ", ".join(p.name + ("/" if p.is_dir() else "") for p in entries[:8])
    raise DatasetError(
        "unknown dataset layout: expected scans/ or images/ (generic), sequences/NN/velodyne/ (KITTI), "
        f"*.log / *.log.gz (CARMEN) or a ROS bag (metadata.yaml, *.bag); found {found}", where=root)


def load_frame(spec: DatasetSpec, i: int) -> np.ndarray:
    """Frame i: lidar -> (M,3) float32, all finite; panorama -> (H,W,3) uint8 RGB, W > H."""
    if not 0 <= i < len(spec.frames):
        raise IndexError(f"frame {i} out of range 0..{len(spec.frames) - 1}")
    if spec.inline_points is not None:
        return spec.inline_points[i].copy()
    if spec.layout == "rosbag":
        return load_bag_frame(spec, i)
    path = spec.root / spec.frames[i].source
    try:
        if spec.modality == "panorama":
            return read_image(path)
        return read_cloud(path)
    except DatasetError:
        raise
    except OSError as e:
        raise DatasetError(f"cannot read frame: {e.strerror or e}", where=path) from None
    except Exception as e:  # any decoder failure on corrupt content is the file's fault, not ours
        raise DatasetError(f"corrupt or unreadable frame ({type(e).__name__}: {e})", where=path) from None


def input_manifest(spec: DatasetSpec) -> list[tuple[str, int, int]]:
    """(name relative to root, size, mtime_ns) of every file the dataset is read from, sorted by name."""
    if spec.layout == "rosbag":
        return bag_manifest(spec)
    names = {rec.source.split("#", 1)[0] if spec.layout == "carmen" else rec.source for rec in spec.frames}
    names.update(spec.side_files)
    manifest = []
    for name in sorted(names):
        try:
            st = os.stat(spec.root / name)  # follows symlinks: the content's size and time count
        except OSError as e:
            raise DatasetError(f"input file vanished or unreadable: {e.strerror}", where=spec.root / name) from None
        manifest.append((name, int(st.st_size), int(st.st_mtime_ns)))
    return manifest


# --------------------------------------------------------------------------------------------------
# dataset.toml and path checks


def _read_toml(root: Path) -> dict:
    path = root / TOML_NAME
    if not path.exists():
        return {}
    if not path.is_file():
        raise DatasetError("is not a file", where=path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"invalid TOML: {e}", where=path) from None
    except OSError as e:
        raise DatasetError(f"cannot read: {e.strerror}", where=path) from None
    for key, value in data.items():
        if key not in TOML_TABLES:
            raise DatasetError(f"unknown table [{key}]{_suggest(key, TOML_TABLES)}", where=path)
        if not isinstance(value, dict):
            raise DatasetError(f"[{key}] must be a table", where=path)
    table = data.get("dataset", {})
    for key, value in table.items():
        if key not in TOML_DATASET_KEYS:
            raise DatasetError(f"unknown key dataset.{key}{_suggest(key, TOML_DATASET_KEYS)}", where=path)
        if not isinstance(value, str) or not value:
            raise DatasetError(f"dataset.{key} must be a non-empty string", where=path)
    if "modality" in table and table["modality"] not in MODALITIES:
        raise DatasetError(
            f"dataset.modality = {table['modality']!r}: must be one of {', '.join(MODALITIES)}"
            f"{_suggest(table['modality'], MODALITIES)}", where=path)
    for key in TOML_PATH_KEYS:
        if key in table:
            _inside(root, table[key], f"{path}: dataset.{key}")
    return data


def _suggest(word: str, choices) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else f" (valid: {', '.join(choices)})"


def _inside(root: Path, rel: str, where: str) -> Path:
    """Resolve a path named in dataset.toml; it must stay inside the dataset folder."""
    if "\x00" in rel:  # a TOML string may hold \u0000; the OS cannot take it (ValueError, not OSError)
        raise DatasetError(f"path {rel!r} contains a NUL character", where=where)
    p = Path(rel)
    if p.is_absolute() or ".." in p.parts:
        raise DatasetError(f"path {rel!r} must be relative and inside the dataset folder", where=where)
    resolved = (root / p).resolve()
    if not resolved.is_relative_to(root.resolve()):
        raise DatasetError(f"path {rel!r} resolves outside the dataset folder (symlink?)", where=where)
    return root / p


def _require_lidar(modality: str | None, layout: str, where: Path) -> None:
    if modality not in (None, "lidar"):
        raise DatasetError(f"dataset.modality = {modality!r}, but a {layout} dataset holds LiDAR scans",
                           where=where)
