"""Dataset readers: find the frames of a dataset, validate its side files, load one frame.

Three layouts are read in place (see DESIGN.md, "Dataset layout"):
  generic  DATASET/[dataset.toml] scans/*.bin|npy|pcd|ply or images/*.png|jpg, [poses.txt], [timestamps.txt]
  kitti    DATASET/sequences/NN/velodyne/*.bin, [DATASET/poses/NN.txt], sequences/NN/calib.txt
  carmen   DATASET/*.log[.gz] (or DATASET is one such file), FLASER messages

Every problem a user can cause is raised as DatasetError naming the file (and line / key).
Frame files are only stat'ed by open_dataset; their content is checked by load_frame.
"""
from __future__ import annotations

import difflib
import gzip
import logging
import math
import os
import struct
import tomllib
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import DatasetError

log = logging.getLogger(__name__)

MAX_POINTS = 20_000_000  # per frame: a header claiming more is rejected before anything is allocated
MAX_PIXELS = 100_000_000  # per panorama
MAX_IMAGE_BYTES = 1 << 30
MAX_HEADER_LINES = 200  # PCD / PLY headers are a handful of lines
MAX_CARMEN_READINGS = 100_000  # readings in one FLASER line
CARMEN_NO_RETURN_RANGE = 50.0  # metres; readings at or above this are "no return"
CARMEN_MAX_FRACTION = 0.98  # readings >= this fraction of the log's largest reading are "no return"

SCAN_SUFFIXES = (".bin", ".npy", ".pcd", ".ply")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MODALITIES = ("lidar", "panorama")
TOML_NAME = "dataset.toml"
TOML_TABLES = ("dataset", "sensor")
TOML_DATASET_KEYS = ("name", "modality", "scans", "images", "poses", "timestamps")
TOML_PATH_KEYS = ("scans", "images", "poses", "timestamps")


@dataclass(frozen=True)
class FrameRecord:
    source: str  # path relative to the dataset root, or "<log>#<k>" for CARMEN scan k
    run: int  # run / sequence id, 0.. in time order (windows must not cross runs)


@dataclass
class DatasetSpec:
    root: Path  # for a CARMEN log given as a file: the folder holding it
    name: str
    modality: str  # "lidar" | "panorama"
    layout: str  # "generic" | "kitti" | "carmen"
    frames: list[FrameRecord]
    poses: np.ndarray | None  # (N,4,4) float64 sensor-to-world
    timestamps: np.ndarray | None  # (N,) float64
    inline_points: list[np.ndarray] | None  # CARMEN: (M,3) float32 per scan, parsed once
    # Side files (poses, timestamps, calib, dataset.toml), relative to root: part of the input manifest.
    side_files: list[str] = field(default_factory=list)
    sensor: dict = field(default_factory=dict)  # the free-form [sensor] table of dataset.toml


# --------------------------------------------------------------------------------------------------
# public API


def open_dataset(root: Path) -> DatasetSpec:
    """Detect the layout of `root`, list its frames in time order, read poses / timestamps if present."""
    root = Path(root)
    if not root.exists():
        raise DatasetError("dataset path does not exist", where=root)
    if root.is_file():
        if _is_carmen_log(root):
            return _open_carmen(root.parent, [root], _carmen_stem(root.name), {}, [])
        raise DatasetError(
            "a dataset must be a folder (or a CARMEN .log / .log.gz file)", where=root)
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
        return _open_generic(root, name, modality, dataset_table, sensor, side)
    if (root / "sequences").is_dir():
        _require_lidar(modality, "kitti", root / TOML_NAME)
        return _open_kitti(root, name, sensor, side)
    logs = [p for p in entries if p.is_file() and _is_carmen_log(p)]
    if logs:
        _require_lidar(modality, "carmen", root / TOML_NAME)
        return _open_carmen(root, logs, name, sensor, side)
    found = ", ".join(p.name + ("/" if p.is_dir() else "") for p in entries[:8])
    raise DatasetError(
        "unknown dataset layout: expected scans/ or images/ (generic), sequences/NN/velodyne/ (KITTI) "
        f"or *.log / *.log.gz (CARMEN); found {found}", where=root)


def load_frame(spec: DatasetSpec, i: int) -> np.ndarray:
    """Frame i: lidar -> (M,3) float32, all finite; panorama -> (H,W,3) uint8 RGB, W > H."""
    if not 0 <= i < len(spec.frames):
        raise IndexError(f"frame {i} out of range 0..{len(spec.frames) - 1}")
    if spec.inline_points is not None:
        return spec.inline_points[i].copy()
    path = spec.root / spec.frames[i].source
    try:
        if spec.modality == "panorama":
            return _read_image(path)
        return _read_cloud(path)
    except DatasetError:
        raise
    except OSError as e:
        raise DatasetError(f"cannot read frame: {e.strerror or e}", where=path) from None
    except Exception as e:  # any decoder failure on corrupt content is the file's fault, not ours
        raise DatasetError(f"corrupt or unreadable frame ({type(e).__name__}: {e})", where=path) from None


def input_manifest(spec: DatasetSpec) -> list[tuple[str, int, int]]:
    """(name relative to root, size, mtime_ns) of every file the dataset is read from, sorted by name."""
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


# --------------------------------------------------------------------------------------------------
# generic layout


def _open_generic(root: Path, name: str, modality: str | None, table: dict, sensor: dict,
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

    poses = _optional_side_file(root, table, "poses", _read_pose_lines, n, side, toml_path)
    timestamps = _optional_side_file(root, table, "timestamps", _read_timestamps, n, side, toml_path)
    return DatasetSpec(root=root, name=name, modality=modality, layout="generic", frames=frames,
                       poses=poses, timestamps=timestamps, inline_points=None, side_files=side,
                       sensor=sensor)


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


# --------------------------------------------------------------------------------------------------
# KITTI odometry layout


def _open_kitti(root: Path, name: str, sensor: dict, side: list[str]) -> DatasetSpec:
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
            cam = _read_pose_lines(pose_path, expected=len(bins))
            # camera-0 poses -> LiDAR poses: P_lidar = inv(Tr) @ P_cam @ Tr
            pose_blocks.append(np.linalg.inv(tr) @ cam @ tr)
            side += [pose_path.relative_to(root).as_posix(), calib_path.relative_to(root).as_posix()]
        else:
            pose_blocks.append(None)
        times_path = seq / "times.txt"
        if times_path.is_file():
            time_blocks.append(_read_timestamps(times_path, expected=len(bins)))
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
    for lineno, line in enumerate(_text_lines(path), start=1):
        key, _, rest = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            vals = _floats(rest, 12, path, lineno)
            return _rigid_4x4(vals, path, lineno)
    raise DatasetError("no 'Tr:' line (Velodyne-to-camera-0, 12 floats)", where=path)


# --------------------------------------------------------------------------------------------------
# poses.txt / timestamps.txt


def _text_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise DatasetError("not a UTF-8 text file", where=path) from None
    except OSError as e:
        raise DatasetError(f"cannot read: {e.strerror}", where=path) from None


def _data_lines(path: Path):
    """(line number, text) of non-blank, non-comment lines."""
    for lineno, line in enumerate(_text_lines(path), start=1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield lineno, s


def _floats(text: str, count: int, path: Path, lineno: int) -> np.ndarray:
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


def _rigid_4x4(vals12: np.ndarray, path: Path, lineno: int) -> np.ndarray:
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
    poses = [_rigid_4x4(_floats(s, 12, path, n), path, n) for n, s in _data_lines(Path(path))]
    return np.stack(poses).astype(np.float64) if poses else np.zeros((0, 4, 4))


def _read_pose_lines(path: Path, expected: int) -> np.ndarray:
    poses = read_pose_file(path)
    if len(poses) != expected:
        raise DatasetError(f"{len(poses)} poses for {expected} frames", where=path)
    return poses


def _read_timestamps(path: Path, expected: int) -> np.ndarray:
    ts = [_floats(s, 1, path, n)[0] for n, s in _data_lines(path)]
    if len(ts) != expected:
        raise DatasetError(f"{len(ts)} timestamps for {expected} frames", where=path)
    return np.asarray(ts, dtype=np.float64)


# --------------------------------------------------------------------------------------------------
# CARMEN logs


def _is_carmen_log(p: Path) -> bool:
    n = p.name.lower()
    return n.endswith(".log") or n.endswith(".log.gz")


def _carmen_stem(name: str) -> str:
    for suffix in (".log.gz", ".log"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def _open_carmen(root: Path, logs: list[Path], name: str, sensor: dict, side: list[str]) -> DatasetSpec:
    frames, points, poses, stamps = [], [], [], []
    for run, path in enumerate(logs):
        scans = _parse_carmen_log(path)
        rel = path.relative_to(root).as_posix()
        for k, (pts, pose, stamp) in enumerate(scans):
            frames.append(FrameRecord(source=f"{rel}#{k}", run=run))
            points.append(pts)
            poses.append(pose)
            stamps.append(stamp)
    return DatasetSpec(root=root, name=name, modality="lidar", layout="carmen", frames=frames,
                       poses=np.stack(poses), timestamps=np.asarray(stamps, dtype=np.float64),
                       inline_points=points, side_files=side, sensor=sensor)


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


def _parse_carmen_log(path: Path) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Each FLASER line -> (points (M,3) float32, pose 4x4, timestamp)."""
    raw_scans = []  # (ranges, x, y, theta, timestamp)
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
        raw_scans.append((vals[:n], vals[n], vals[n + 1], vals[n + 2], float(vals[n + 6])))
    if not raw_scans:
        raise DatasetError("no FLASER laser scans in log", where=path)
    log_max = max(float(r.max()) for r, *_ in raw_scans)
    no_return = min(CARMEN_MAX_FRACTION * log_max, CARMEN_NO_RETURN_RANGE)
    out = []
    for ranges, x, y, theta, stamp in raw_scans:
        n = len(ranges)
        angles = np.linspace(-math.pi / 2, math.pi / 2, n) if n > 1 else np.zeros(1)
        keep = (ranges > 0) & (ranges < no_return)
        r, a = ranges[keep], angles[keep]
        pts = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], axis=1).astype(np.float32)
        c, s = math.cos(theta), math.sin(theta)
        pose = np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)
        out.append((pts, pose, stamp))
    return out


# --------------------------------------------------------------------------------------------------
# point cloud files


def _check_bin_size(path: Path, size: int) -> None:
    if size % 16:
        raise DatasetError(f"size {size} bytes is not a multiple of 16 (float32 x,y,z,intensity records)",
                           where=path)
    if size // 16 > MAX_POINTS:
        raise DatasetError(f"{size // 16} points exceeds the limit of {MAX_POINTS} per frame", where=path)


def _read_cloud(path: Path) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix == ".bin":
        _check_bin_size(path, path.stat().st_size)
        pts = np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3]
    elif suffix == ".npy":
        pts = _read_npy(path)
    elif suffix == ".pcd":
        pts = _read_pcd(path)
    elif suffix == ".ply":
        pts = _read_ply(path)
    else:
        raise DatasetError(f"unsupported scan format {suffix!r}", where=path)
    return _finite_xyz(pts, path)


def _finite_xyz(pts: np.ndarray, path: Path) -> np.ndarray:
    pts = np.asarray(pts)
    if pts.dtype.kind == "f" and not np.all(np.isfinite(pts)):
        bad = int((~np.isfinite(pts).all(axis=1)).sum())
        raise DatasetError(f"{bad} point(s) with NaN or infinite coordinates", where=path)
    with np.errstate(over="ignore"):
        out = np.ascontiguousarray(pts, dtype=np.float32)
    if not np.all(np.isfinite(out)):
        raise DatasetError("coordinates beyond the float32 range", where=path)
    return out


def _check_count(count: int, path: Path) -> None:
    if count > MAX_POINTS:
        raise DatasetError(f"declares {count} points, over the limit of {MAX_POINTS} per frame", where=path)


def _read_npy(path: Path) -> np.ndarray:
    fmt = np.lib.format
    with open(path, "rb") as f:
        try:
            version = fmt.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = fmt.read_array_header_2_0(f)
            else:
                raise DatasetError(f"unsupported .npy format version {version}", where=path)
        except DatasetError:
            raise
        except Exception as e:
            raise DatasetError(f"not a valid .npy file ({e})", where=path) from None
        offset = f.tell()
    if dtype.hasobject:
        raise DatasetError("holds pickled Python objects; refused (save a plain float array)", where=path)
    if dtype.kind != "f" or dtype.fields is not None or dtype.subdtype is not None:
        raise DatasetError(f"dtype {dtype} is not a float type", where=path)
    if len(shape) != 2 or shape[1] not in (3, 4):
        raise DatasetError(f"shape {shape}: expected (M, 3) or (M, 4)", where=path)
    _check_count(shape[0], path)
    if path.stat().st_size - offset < shape[0] * shape[1] * dtype.itemsize:
        raise DatasetError("truncated .npy file", where=path)
    # the header is checked: read the data directly (np.load would parse the header again)
    arr = np.fromfile(path, dtype=dtype, count=shape[0] * shape[1], offset=offset)
    return arr.reshape(shape, order="F" if fortran else "C")[:, :3]


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _header_lines(f, path: Path, last_key: bytes) -> list[str]:
    """Read text header lines up to and including the one starting with `last_key`."""
    lines = []
    for _ in range(MAX_HEADER_LINES):
        raw = f.readline(4096)
        if not raw:
            raise DatasetError("file ends inside the header", where=path)
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise DatasetError("header is not ASCII text", where=path) from None
        lines.append(line)
        if line.split(maxsplit=1)[:1] == [last_key.decode()]:
            return lines
    raise DatasetError(f"no {last_key.decode()} line within {MAX_HEADER_LINES} header lines", where=path)


def _int(text: str, what: str, path: Path, minimum: int = 0) -> int:
    try:
        v = int(text)
    except ValueError:
        raise DatasetError(f"header {what}: {text!r} is not an integer", where=path) from None
    if v < minimum:
        raise DatasetError(f"header {what}: {v} below {minimum}", where=path)
    return v


def _unique_names(names: list[str]) -> list[str]:
    out, seen = [], {}
    for n in names:
        k = seen.get(n, 0)
        seen[n] = k + 1
        out.append(n if k == 0 else f"{n}__{k}")
    return out


def _read_pcd(path: Path) -> np.ndarray:
    with open(path, "rb") as f:
        header = {}
        for line in _header_lines(f, path, b"DATA"):
            if not line or line.startswith("#"):
                continue
            key, *vals = line.split()
            header[key.upper()] = vals
        data_offset = f.tell()
        fields = header.get("FIELDS")
        if not fields:
            raise DatasetError("header has no FIELDS", where=path)
        if not {"x", "y", "z"} <= set(fields):
            raise DatasetError(f"FIELDS {' '.join(fields)} lack x, y, z", where=path)
        sizes = [_int(s, "SIZE", path, 1) for s in header.get("SIZE", [])]
        types = [t.upper() for t in header.get("TYPE", [])]
        counts = [_int(c, "COUNT", path, 1) for c in header.get("COUNT", ["1"] * len(fields))]
        if not len(sizes) == len(types) == len(counts) == len(fields):
            raise DatasetError("FIELDS, SIZE, TYPE and COUNT differ in length", where=path)
        if header.get("POINTS"):
            points = _int(header["POINTS"][0], "POINTS", path)
        elif header.get("WIDTH"):
            points = _int(header["WIDTH"][0], "WIDTH", path) * _int((header.get("HEIGHT") or ["1"])[0],
                                                                   "HEIGHT", path)
        else:
            raise DatasetError("header has neither POINTS nor WIDTH", where=path)
        _check_count(points, path)
        mode = header["DATA"][0].lower() if header["DATA"] else ""
        names = _unique_names(fields)
        for axis in "xyz":
            if counts[fields.index(axis)] != 1:
                raise DatasetError(f"field {axis} has COUNT != 1", where=path)
        for t, s in zip(types, sizes):
            if (t, s) not in _PCD_TYPES:
                raise DatasetError(f"unsupported field TYPE {t} SIZE {s}", where=path)
        if mode == "ascii":
            return _pcd_ascii(f.read(), names, counts, points, path)
        if mode == "binary":
            dtype = np.dtype([(n, "<" + _PCD_TYPES[(t, s)], (c,) if c > 1 else ())
                              for n, t, s, c in zip(names, types, sizes, counts)])
            need = points * dtype.itemsize
            data = f.read(need)
            if len(data) < need:
                raise DatasetError(f"truncated binary data: {len(data)} of {need} bytes", where=path)
            rec = np.frombuffer(data, dtype=dtype, count=points)
            return np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
        if mode == "binary_compressed":
            return _pcd_compressed(path, data_offset, points)
        raise DatasetError(f"unknown DATA mode {mode!r} (ascii, binary, binary_compressed)", where=path)


def _pcd_ascii(body: bytes, names: list[str], counts: list[int], points: int, path: Path) -> np.ndarray:
    per_point = sum(counts)
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise DatasetError("ascii DATA holds non-ASCII bytes", where=path) from None
    tokens = text.split()
    try:
        vals = np.array(tokens, dtype=np.float64) if tokens else np.zeros(0)
    except ValueError:
        vals = None
    if vals is None or len(tokens) != points * per_point:
        # find the first line at fault to tell the user where
        rows = [ln for ln in text.splitlines() if ln.strip()]
        for k, ln in enumerate(rows[:points]):
            parts = ln.split()
            try:
                ok = len(parts) == per_point and bool([float(p) for p in parts])
            except ValueError:
                ok = False
            if not ok:
                raise DatasetError(f"ascii DATA point {k}: expected {per_point} numbers: {ln[:80]!r}", where=path)
        raise DatasetError(f"ascii DATA holds {len(rows)} rows for {points} POINTS", where=path)
    vals = vals.reshape(points, per_point)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    cols = [offsets[names.index(a)] for a in "xyz"]
    return vals[:, cols]


def _pcd_compressed(path: Path, data_offset: int, points: int) -> np.ndarray:
    """binary_compressed (LZF) PCD: decoded by open3d, after checking the sizes it declares."""
    with open(path, "rb") as f:
        f.seek(data_offset)
        head = f.read(8)
    if len(head) < 8:
        raise DatasetError("truncated binary_compressed data", where=path)
    _, raw_size = struct.unpack("<II", head)
    if raw_size > MAX_POINTS * 64:
        raise DatasetError(f"declares {raw_size} uncompressed bytes, over the limit", where=path)
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(str(path), format="pcd", remove_nan_points=False,
                                        remove_infinite_points=False)
    pts = np.asarray(cloud.points, dtype=np.float64)
    if len(pts) != points:
        raise DatasetError(f"binary_compressed data decoded to {len(pts)} of {points} points", where=path)
    return pts


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(path: Path) -> np.ndarray:
    with open(path, "rb") as f:
        if f.readline(16).strip() != b"ply":
            raise DatasetError("not a PLY file (first line must be 'ply')", where=path)
        fmt = None
        elements: list[tuple[str, int, list[tuple[str, str | None]]]] = []  # name, count, [(prop, type|None=list)]
        for line in _header_lines(f, path, b"end_header")[:-1]:
            parts = line.split()
            if not parts or parts[0] in ("comment", "obj_info"):
                continue
            if parts[0] == "format" and len(parts) >= 2:
                fmt = parts[1]
            elif parts[0] == "element" and len(parts) == 3:
                elements.append((parts[1], _int(parts[2], f"element {parts[1]}", path), []))
            elif parts[0] == "property" and elements and len(parts) == 3:
                if parts[1] not in _PLY_TYPES:
                    raise DatasetError(f"unknown property type {parts[1]!r}", where=path)
                elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
            elif parts[0] == "property" and elements and len(parts) == 5 and parts[1] == "list":
                elements[-1][2].append((parts[4], None))
            else:
                raise DatasetError(f"bad header line {line[:60]!r}", where=path)
        endian = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
        if fmt not in endian:
            raise DatasetError(f"unknown PLY format {fmt!r}", where=path)
        names = [e[0] for e in elements]
        if "vertex" not in names:
            raise DatasetError("no vertex element", where=path)
        vi = names.index("vertex")
        _, count, props = elements[vi]
        _check_count(count, path)
        prop_names = [p for p, _ in props]
        if not {"x", "y", "z"} <= set(prop_names):
            raise DatasetError("vertex element lacks x, y, z properties", where=path)
        if any(t is None for _, t in props):
            raise DatasetError("list properties in the vertex element are not supported", where=path)
        if fmt == "ascii":
            skip_rows = sum(e[1] for e in elements[:vi])
            return _ply_ascii(f.read(), skip_rows, count, prop_names, path)
        order = endian[fmt]
        skip = 0
        for ename, ecount, eprops in elements[:vi]:
            if any(t is None for _, t in eprops):
                raise DatasetError(f"element {ename!r} with list properties before vertex: unsupported",
                                   where=path)
            _check_count(ecount, path)
            skip += ecount * sum(np.dtype(t).itemsize for _, t in eprops)
        dtype = np.dtype([(n, order + t) for n, t in zip(_unique_names(prop_names), (t for _, t in props))])
        f.seek(skip, os.SEEK_CUR)
        need = count * dtype.itemsize
        data = f.read(need)
        if len(data) < need:
            raise DatasetError(f"truncated vertex data: {len(data)} of {need} bytes", where=path)
        rec = np.frombuffer(data, dtype=dtype, count=count)
        return np.stack([rec["x"], rec["y"], rec["z"]], axis=1)


def _ply_ascii(body: bytes, skip_rows: int, count: int, prop_names: list[str], path: Path) -> np.ndarray:
    try:
        rows = body.decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise DatasetError("ascii body holds non-ASCII bytes", where=path) from None
    rows = [r for r in rows if r.strip()][skip_rows: skip_rows + count]
    if len(rows) < count:
        raise DatasetError(f"{len(rows)} vertex rows for {count} declared", where=path)
    cols = [prop_names.index(a) for a in "xyz"]
    out = np.empty((count, 3), dtype=np.float64)
    for k, r in enumerate(rows):
        parts = r.split()
        if len(parts) != len(prop_names):
            raise DatasetError(f"vertex {k}: expected {len(prop_names)} values, found {len(parts)}", where=path)
        try:
            out[k] = [float(parts[c]) for c in cols]
        except ValueError:
            raise DatasetError(f"vertex {k}: not a number", where=path) from None
    return out


# --------------------------------------------------------------------------------------------------
# panoramas


def _image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header without decoding; None when not recognised."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return struct.unpack(">II", data[16:24])
    if data[:2] == b"\xff\xd8":
        pos = 2
        while pos + 9 < len(data):
            if data[pos] != 0xFF:
                return None
            marker = data[pos + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                pos += 2
                continue
            seg_len = struct.unpack(">H", data[pos + 2: pos + 4])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                h, w = struct.unpack(">HH", data[pos + 5: pos + 9])
                return w, h
            pos += 2 + seg_len
    return None


def _read_image(path: Path) -> np.ndarray:
    import cv2

    size = path.stat().st_size
    if size > MAX_IMAGE_BYTES:
        raise DatasetError(f"image file of {size} bytes is over the limit", where=path)
    data = path.read_bytes()
    dims = _image_size(data)
    if dims is not None and dims[0] * dims[1] > MAX_PIXELS:
        raise DatasetError(f"image of {dims[0]}x{dims[1]} pixels is over the limit of {MAX_PIXELS}", where=path)
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.size == 0:
        raise DatasetError("unreadable or corrupt image", where=path)
    h, w = bgr.shape[:2]
    if h * w > MAX_PIXELS:
        raise DatasetError(f"image of {w}x{h} pixels is over the limit of {MAX_PIXELS}", where=path)
    if w <= h:
        raise DatasetError(f"image is {w}x{h}: an equirectangular panorama must be wider than tall", where=path)
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
