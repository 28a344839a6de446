"""Ingest: read every frame once, write the frame table and the per-frame tensors later stages need.

Network inputs go into one memory-mapped .npy; verification data (downsampled clouds with normals and
Scan Contexts, or ORB keypoints) into flat files with offsets. Frames are prepared in parallel chunks
through the executor; each chunk task carries only its own frame records."""
from __future__ import annotations

import dataclasses
import errno
import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.errors import DatasetError

VERSION = 1
SECTIONS = ("ingest",)


def _prepare_lidar(raw: np.ndarray, index: int, p: dict) -> dict:
    from stages.io.frames import finite_xyz, network_input_of_finite, verification_cloud_of_finite
    from stages.geometry.scancontext import scan_context
    from stages.io.polar import polar_image

    # cloud_network_input and cloud_for_verification, sharing the finite points and their ranges
    pts = finite_xyz(raw)
    ranges = np.linalg.norm(pts, axis=1)
    net = network_input_of_finite(pts, ranges, p["lidar_points"], p["min_range"], p["max_range"], seed=index)
    xyz, normals = verification_cloud_of_finite(pts, ranges, p["verify_voxel"], p["max_range"], p["normal_radius"],
                                                p["normal_max_nn"])
    sc = scan_context(raw, p["sc_rings"], p["sc_sectors"], p["max_range"])
    polar = polar_image(raw, p["polar_rings"], p["polar_sectors"], p["min_range"], p["max_range"])
    return {"net": net, "a": xyz.astype(np.float32), "b": normals.astype(np.float32), "sc": sc, "polar": polar}


def _prepare_panorama(raw: np.ndarray, index: int, p: dict) -> dict:
    from stages.io.frames import panorama_gray, panorama_network_input
    from stages.geometry.orb import panorama_keypoints

    net = panorama_network_input(raw, p["panorama_height"], p["panorama_width"])
    gray = panorama_gray(raw, p["gray_width"])
    xy, desc = panorama_keypoints(gray, p["orb_features"])
    return {"net": net, "a": xy.astype(np.float32), "b": desc.astype(np.uint8), "gray_size": gray.shape[::-1]}


def prepare_chunk(task: dict) -> list[dict]:
    """Worker side: load and preprocess a few frames; a bad frame becomes an error record, not a crash."""
    from stages.io.dataset import load_frame

    spec, first, params = task["spec"], task["first"], task["params"]
    prepare = _prepare_lidar if spec.modality == "lidar" else _prepare_panorama
    out = []
    for local in range(len(spec.frames)):
        index = first + local
        try:
            out.append(prepare(load_frame(spec, local), index, params))
        except DatasetError as exc:
            out.append({"error": str(exc)})
    return out


def _chunk_specs(spec, chunk: int) -> list[tuple[int, object]]:
    chunks = []
    for first in range(0, len(spec.frames), chunk):
        stop = first + chunk
        sub = dataclasses.replace(
            spec, frames=spec.frames[first:stop], poses=None, timestamps=None, odometry=None,
            inline_points=spec.inline_points[first:stop] if spec.inline_points is not None else None)
        chunks.append((first, sub))
    return chunks


def _vertical_fov(spec, p: dict) -> float:
    """Radians covered by the panorama's rows: config, else the dataset's sensor notes, else 180 degrees."""
    import math

    deg = p["panorama_vertical_fov_deg"] or spec.sensor.get("fov_vertical_deg", 180.0)
    if not isinstance(deg, (int, float)) or not 0 < deg <= 180:
        raise DatasetError(f"[sensor] fov_vertical_deg must be a number in (0, 180], got {deg!r}",
                           where=spec.root / "dataset.toml")
    return math.radians(float(deg))


def _open_allocated_memmap(path: Path, shape: tuple[int, ...]) -> np.memmap:
    """A new float32 .npy memory map whose blocks are reserved on disk up front.

    open_memmap makes a sparse file; stores into its pages on a full disk kill the process with SIGBUS
    instead of raising. Reserving the blocks first turns a full disk into an OSError naming the file."""
    array = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=shape)
    try:
        with open(path, "r+b") as handle:
            os.posix_fallocate(handle.fileno(), 0, os.fstat(handle.fileno()).st_size)
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            return array  # a file system without fallocate: keep the sparse file (best effort)
        del array
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    return array


def _compact_rows(path: Path, rows: int, shape: tuple[int, ...]) -> None:
    """Keep the first `rows` rows of a .npy memory map (frames were dropped), in bounded memory."""
    full = np.load(path, mmap_mode="r")
    tmp = path.with_name(path.stem + ".tmp.npy")
    compact = _open_allocated_memmap(tmp, (rows,) + tuple(shape[1:]))
    for start in range(0, rows, 4096):
        compact[start:start + 4096] = full[start:min(start + 4096, rows)]
    compact.flush()
    del compact, full
    tmp.replace(path)


def _sensor_settings(spec, p: dict) -> dict:
    """Measured facts of the scans (a sample) and, for 2D laser scans, the settings derived from them."""
    from stages.geometry.sensor_settings import derive_settings, measure_scans
    from stages.io.dataset import load_frame

    def sample(count: int) -> list:
        last = max(len(spec.frames) - 1, 0)
        picks = np.unique(np.linspace(0, last, min(len(spec.frames), count)).round().astype(int))
        scans = []
        for i in picks.tolist():
            try:
                scans.append(np.asarray(load_frame(spec, i))[:, :3])
            except DatasetError:
                continue  # a bad frame is reported by its chunk
        return scans

    scans = sample(10)  # a few first: 3D LiDAR only records what it measured
    try:
        measured = measure_scans(scans)
    except ValueError:  # no frame, or only empty scans
        return None
    if not measured["planar"]:
        return measured
    scans = sample(200)
    measured = measure_scans(scans)
    return {**measured, **derive_settings(measured, scans, voxel=p["planar_voxel"] or None)}


def _yaw(poses: np.ndarray) -> np.ndarray:
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    from stages.io.formats import frames_schema

    p = conf["ingest"]
    spec = env.dataset
    n = len(spec.frames)
    sensor = _sensor_settings(spec, p) if spec.modality == "lidar" else None
    if sensor is not None and sensor["planar"]:  # 2D laser: a 0.75 m voxel leaves ~25 points of an indoor scan
        p = {**p, "verify_voxel": sensor["voxel"], "normal_radius": sensor["normal_radius"]}
        env.log.info("ingest: 2D laser scans (median range %.1f m, %d points): verification voxel %.3f m",
                     sensor["median_range"], sensor["points_per_scan"], sensor["voxel"])
    tasks = [{"spec": sub, "first": first, "params": p} for first, sub in _chunk_specs(spec, p["chunk_frames"])]
    results = env.executor.map(prepare_chunk, tasks)
    results = env.progress(results, total=len(tasks), desc=f"ingest ({p['chunk_frames']}/task)")

    net_path = out / "net_input.npy"
    net_mm = sc_mm = polar_mm = None  # per-frame tensors go straight to disk: memory stays flat in N
    kept: list[int] = []
    dropped: list[dict] = []
    offsets = [0]
    gray_size = None
    suffix_a, suffix_b = ("verify_xyz.f32", "verify_normals.f32") if spec.modality == "lidar" \
        else ("kp_xy.f32", "kp_desc.u8")
    prefix = "verify" if spec.modality == "lidar" else "kp"
    with open(out / suffix_a, "wb") as file_a, open(out / suffix_b, "wb") as file_b:
        index = 0
        for chunk in results:
            for rec in chunk:
                if "error" in rec:
                    if p["on_bad_frame"] == "error":
                        raise DatasetError(rec["error"])  # the message already names the file
                    dropped.append({"frame": index, "source": spec.frames[index].source, "reason": rec["error"]})
                    env.log.warning("skipping frame %d: %s", index, rec["error"])
                    index += 1
                    continue
                if net_mm is None:
                    net_mm = _open_allocated_memmap(net_path, (n,) + rec["net"].shape)
                net_mm[len(kept)] = rec["net"]
                file_a.write(np.ascontiguousarray(rec["a"]).tobytes())
                file_b.write(np.ascontiguousarray(rec["b"]).tobytes())
                offsets.append(offsets[-1] + len(rec["a"]))
                if "sc" in rec:
                    if sc_mm is None:
                        sc_mm = _open_allocated_memmap(out / "scan_context.npy", (n,) + rec["sc"].shape)
                    sc_mm[len(kept)] = rec["sc"]
                if "polar" in rec:  # the polar backbone's network input
                    if polar_mm is None:
                        polar_mm = _open_allocated_memmap(out / "polar_input.npy", (n,) + rec["polar"].shape)
                    polar_mm[len(kept)] = rec["polar"]
                gray_size = rec.get("gray_size", gray_size)
                kept.append(index)
                index += 1
    if net_mm is None:
        raise DatasetError("no readable frame", where=spec.root)
    shapes = {}
    for name, mm in (("net_input.npy", net_mm), ("scan_context.npy", sc_mm), ("polar_input.npy", polar_mm)):
        if mm is not None:
            mm.flush()
            shapes[name] = mm.shape
    del net_mm, sc_mm, polar_mm, mm  # unmapped before compacting
    if len(kept) < n:  # frames were dropped: keep only the rows written
        for name, shape in shapes.items():
            _compact_rows(out / name, len(kept), shape)
    np.save(out / f"{prefix}_offsets.npy", np.asarray(offsets, dtype=np.int64))

    keep = np.asarray(kept, dtype=np.int64)
    columns = {"frame": np.arange(len(keep), dtype=np.int64),
               "source": [spec.frames[i].source for i in keep],
               "run": np.asarray([spec.frames[i].run for i in keep], dtype=np.int32),
               "timestamp": spec.timestamps[keep] if spec.timestamps is not None else [None] * len(keep)}
    if spec.poses is not None:
        poses = spec.poses[keep]
        np.save(out / "poses.npy", poses)
        columns.update(gt_x=poses[:, 0, 3], gt_y=poses[:, 1, 3], gt_z=poses[:, 2, 3], gt_yaw=_yaw(poses))
    else:
        columns.update({k: [None] * len(keep) for k in ("gt_x", "gt_y", "gt_z", "gt_yaw")})
    if spec.odometry is not None:  # the dataset's own odometry (a ROS bag's nav_msgs/Odometry), per kept frame
        np.save(out / "odometry.npy", spec.odometry[keep])
    pq.write_table(pa.table(columns, schema=frames_schema()), out / "frames.parquet")
    meta = {"vertical_fov": _vertical_fov(spec, p) if spec.modality == "panorama" else None,
            "modality": spec.modality, "layout": spec.layout, "name": spec.name, "frames": len(keep),
            "input_frames": n, "has_poses": spec.poses is not None, "gray_size": gray_size,
            "dataset_root": str(spec.root), "sensor_settings": sensor}
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    (out / "report").mkdir(exist_ok=True)
    (out / "report" / "dropped_frames.json").write_text(json.dumps(dropped, indent=2))
    return {"frames": len(keep), "dropped": len(dropped)}
