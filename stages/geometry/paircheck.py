"""The geometric check of frame pairs, shared by calibrate (temporal pairs) and verify (candidates).

Work is cut into shards; each shard task carries the per-frame data it needs (downsampled clouds with
normals and Scan Contexts, or keypoints), so a task runs on any worker, local or on a remote dask node."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

CHECK_SCHEMA = pa.schema([
    ("src", pa.int64()), ("dst", pa.int64()), ("ok", pa.bool_()), ("reason", pa.string()),
    ("score", pa.float32()), ("rmse", pa.float32()), ("inliers", pa.int32()), ("yaw", pa.float32()),
    ("relative_pose", pa.list_(pa.float64(), 16)),
])
# panoramas also record the rotation-compensated parallax of the inliers (radians): verify reads distance from it
PANORAMA_SCHEMA = CHECK_SCHEMA.append(pa.field("parallax", pa.float32()))


class FrameStore:
    """Read-only view of the verification data ingest wrote (memory-mapped)."""

    def __init__(self, frames_dir: Path):
        self.dir = frames_dir
        self.meta = json.loads((frames_dir / "meta.json").read_text())
        self.modality = self.meta["modality"]
        self.mirror = False
        self.sub_offsets = self.sub_xyz = self.sub_normals = None
        self.submap_span = 0
        self.confirm_above: float | None = None
        if self.modality == "lidar":
            self.offsets = np.load(frames_dir / "verify_offsets.npy")
            self.xyz = np.memmap(frames_dir / "verify_xyz.f32", dtype=np.float32, mode="r").reshape(-1, 3)
            self.normals = np.memmap(frames_dir / "verify_normals.f32", dtype=np.float32, mode="r").reshape(-1, 3)
            self.sc = np.load(frames_dir / "scan_context.npy", mmap_mode="r")
        else:
            self.offsets = np.load(frames_dir / "kp_offsets.npy")
            self.kp_xy = np.memmap(frames_dir / "kp_xy.f32", dtype=np.float32, mode="r").reshape(-1, 2)
            self.kp_desc = np.memmap(frames_dir / "kp_desc.u8", dtype=np.uint8, mode="r").reshape(-1, 32)
            self.schema = PANORAMA_SCHEMA  # run_sharded reads the shards with it

    def frame(self, i: int) -> tuple:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        if self.modality == "lidar":
            return np.array(self.xyz[a:b]), np.array(self.normals[a:b]), np.array(self.sc[i])
        return np.array(self.kp_xy[a:b]), np.array(self.kp_desc[a:b])

    def with_submaps(self, calibration_dir: Path, max_frames: int, confirm_above: float | None = None) -> "FrameStore":
        """This store registering each pair's second frame against the first frame's local submap (calibrate's
        submap_*.f32), where calibrate wrote them; a pair at most max_frames apart keeps scan against scan (the
        submap would hold the second frame itself).

        confirm_above (verify): a pair whose check reaches this fitness (within max_rmse and max_translation)
        is checked the other way too, the first frame's scan against the second's submap, and scores the
        lower of the two. A look-alike stretch of street fits a larger map one way more often than both
        ways (kitti05:1500: the second direction kept 950 of 951 correct acceptances and 1 of 38 wrong)."""
        self.confirm_above = confirm_above
        if (calibration_dir / "submap_offsets.npy").is_file():
            self.sub_offsets = np.load(calibration_dir / "submap_offsets.npy")
            self.sub_xyz = np.memmap(calibration_dir / "submap_xyz.f32", dtype=np.float32, mode="r").reshape(-1, 3)
            self.sub_normals = np.memmap(calibration_dir / "submap_normals.f32", dtype=np.float32,
                                         mode="r").reshape(-1, 3)
            self.submap_span = int(max_frames)
        return self

    def submap(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = int(self.sub_offsets[i]), int(self.sub_offsets[i + 1])
        return np.array(self.sub_xyz[a:b]), np.array(self.sub_normals[a:b])

    def mirrored(self) -> "FrameStore":
        """This store checking each pair's second frame against the mirror image of its cloud (y -> -y): the
        scene's statistics, but no rigid motion maps one onto the other (calibrate's empirical null)."""
        if self.modality != "lidar":
            raise ValueError(f"a mirror null needs LiDAR clouds, not {self.modality}")
        self.mirror = True
        return self

    def tasks(self, pairs: np.ndarray, shard_pairs: int, params: dict) -> list[dict]:
        out = []
        for start in range(0, len(pairs), shard_pairs):
            shard = pairs[start:start + shard_pairs]
            frames = {int(i): self.frame(int(i)) for i in np.unique(shard)}
            targets = {}
            if self.sub_offsets is not None:
                far = shard[np.abs(shard[:, 1] - shard[:, 0]) > self.submap_span]
                with_submap = far if self.confirm_above is not None else far[:, 0]  # confirming needs both
                targets = {int(i): self.submap(int(i)) for i in np.unique(with_submap)}
            out.append({"modality": self.modality, "pairs": shard, "frames": frames, "params": params,
                        "mirror": self.mirror, "targets": targets, "submap_span": self.submap_span,
                        "confirm_above": self.confirm_above,
                        "image_size": self.meta.get("gray_size"), "vertical_fov": self.meta.get("vertical_fov")})
        return out


def check_shard(task: dict) -> pa.Table:
    """Geometric check of every pair (a, b), a < b; relative pose maps b's points into a's frame."""
    if task["modality"] == "planar":  # 2D laser scans / submaps: the correlative matcher (paircheck2d)
        from stages.geometry.paircheck2d import check_planar_shard

        return check_planar_shard(task)
    pairs, frames, params = task["pairs"], task["frames"], task["params"]
    schema = CHECK_SCHEMA if task["modality"] == "lidar" else PANORAMA_SCHEMA
    rows = {name: [] for name in schema.names}
    if task["modality"] == "lidar":
        import open3d as o3d

        from stages.geometry.icp import PreparedCloud, register_prepared, yaw_seeds_from_scan_context

        prepared: dict[tuple[int, bool], tuple] = {}  # a frame is in several pairs: cleaned and converted once
        targets = task.get("targets", {})  # frame -> its submap's (points, normals)
        prepared_targets: dict[int, PreparedCloud] = {}  # most second frames' submaps are never needed

        def submap(i: int) -> PreparedCloud:
            if i not in prepared_targets:
                prepared_targets[i] = PreparedCloud(*targets[i])
            return prepared_targets[i]

        def register(source: PreparedCloud, target: PreparedCloud, sc_source, sc_target) -> dict:
            return register_prepared(source, target, yaw_seeds_from_scan_context(
                sc_source, sc_target, extra=params["yaw_seeds_extra"]), max_correspondence=params["max_correspondence"],
                iterations=params["icp_iterations"], min_points=params["min_points"])

        def cloud(i: int, mirror: bool = False) -> tuple:
            """(PreparedCloud, Scan Context) of frame i, or of its mirror image (y -> -y, sectors reversed)."""
            if (i, mirror) not in prepared:
                xyz, normals, sc = frames[i]
                if mirror:
                    flip = np.array([1.0, -1.0, 1.0], dtype=np.float32)
                    xyz, normals, sc = xyz * flip, normals * flip, np.ascontiguousarray(sc[:, ::-1])
                prepared[i, mirror] = (PreparedCloud(xyz, normals), sc)
            return prepared[i, mirror]

        # open3d's ICP sums its normal equations in TBB reductions whose order depends on thread timing:
        # with several threads the same pair gives poses differing in the last bits from run to run, and a
        # resumed run would not reproduce an uninterrupted one. One thread per worker is bit-reproducible.
        o3d.utility.set_max_threads(1)
    else:
        import cv2

        from stages.geometry.panorama import verify_panorama_pair

        cv2.setNumThreads(1)  # one thread per worker; the executor runs one worker per core
    for a, b in pairs:
        a, b = int(a), int(b)
        if task["modality"] == "lidar":
            (source, sc_b), (target, sc_a) = cloud(b, bool(task.get("mirror"))), cloud(a)
            use_submaps = abs(b - a) > task.get("submap_span", 0) and a in targets
            res = register(source, submap(a) if use_submaps else target, sc_b, sc_a)
            confirm = task.get("confirm_above")
            if use_submaps and confirm is not None and b in targets and _passes(res, confirm, params):
                back = register(target, submap(b), sc_a, sc_b)  # a's scan against b's submap
                back_score = back["fitness"] if _passes(back, 0.0, params) else 0.0
                if back_score < res["fitness"]:
                    res = {**res, "fitness": back_score,
                           "reason": "" if back_score >= confirm else f"the other direction scored {back_score:.3f}"}
            score, rmse, inliers = res.get("fitness", 0.0), res.get("rmse", np.nan), -1
        else:
            xy_a, desc_a = frames[a]
            xy_b, desc_b = frames[b]
            width, height = task["image_size"]
            res = verify_panorama_pair(xy_a, desc_a, xy_b, desc_b, width, height, ratio=params["ratio"],
                                       ransac_threshold_deg=params["ransac_threshold_deg"],
                                       ransac_iterations=params["ransac_iterations"],
                                       min_matches=params["min_matches"], seed=a * 1_000_003 + b,
                                       vertical_fov=task["vertical_fov"])
            score, rmse, inliers = float(res.get("inliers", 0)), np.nan, int(res.get("inliers", 0))
            rows["parallax"].append(res.get("parallax", np.nan))
        transform = np.asarray(res.get("transform", np.eye(4)), dtype=np.float64).reshape(16)
        rows["src"].append(a)
        rows["dst"].append(b)
        rows["ok"].append(bool(res.get("ok", False)))
        rows["reason"].append(str(res.get("reason", "")))
        rows["score"].append(float(score) if res.get("ok", False) else 0.0)
        rows["rmse"].append(float(rmse) if rmse is not None else np.nan)
        rows["inliers"].append(inliers)
        rows["yaw"].append(float(res.get("yaw", 0.0)))
        rows["relative_pose"].append(transform.tolist())
    return pa.table(rows, schema=schema)


def _passes(res: dict, threshold: float, params: dict) -> bool:
    """A LiDAR registration verify would accept at this fitness threshold (its RMSE and translation limits)."""
    return bool(res.get("ok") and res["fitness"] >= threshold and res["rmse"] <= params["max_rmse"]
                and np.linalg.norm(np.asarray(res["transform"])[:3, 3]) <= params["max_translation"])


def check_params(verify_cfg: dict) -> dict:
    return {"max_rmse": verify_cfg["max_rmse"], "max_translation": verify_cfg["max_translation"],
            "max_correspondence": verify_cfg["max_correspondence"], "icp_iterations": verify_cfg["icp_iterations"],
            "min_points": verify_cfg["min_points"], "yaw_seeds_extra": 1, "ratio": verify_cfg["ratio"],
            "ransac_threshold_deg": verify_cfg["ransac_threshold_deg"],
            "ransac_iterations": verify_cfg["ransac_iterations"], "min_matches": 12}


def run_sharded(store: FrameStore, pairs: np.ndarray, verify_cfg: dict, shard_dir: Path, executor,
                progress=None, desc: str = "pairs") -> pa.Table:
    """Check pairs shard by shard; finished shards (atomic files) are kept so a killed run resumes."""
    layout = {"pairs": int(len(pairs)), "shard_pairs": int(verify_cfg["shard_pairs"])}
    layout_file = shard_dir / "layout.json"
    if shard_dir.exists() and (not layout_file.is_file() or json.loads(layout_file.read_text()) != layout):
        shutil.rmtree(shard_dir)  # shards of another split (shard_pairs is not in the cache key)
    shard_dir.mkdir(parents=True, exist_ok=True)
    layout_file.write_text(json.dumps(layout))
    tasks = store.tasks(pairs, verify_cfg["shard_pairs"], check_params(verify_cfg))
    names = [shard_dir / f"shard_{k:06d}.parquet" for k in range(len(tasks))]
    todo = [k for k, name in enumerate(names) if not name.is_file()]
    results = executor.map(check_shard, [tasks[k] for k in todo])
    if progress is not None:
        results = progress(results, total=len(todo), desc=desc)
    for k, table in zip(todo, results):
        tmp = names[k].with_suffix(".tmp")
        pq.write_table(table, tmp)
        tmp.replace(names[k])
    schema = getattr(store, "schema", CHECK_SCHEMA)  # a store may record more per pair (panoramas, PlanarStore)
    tables = [pq.read_table(name, schema=schema) for name in names]
    return pa.concat_tables(tables) if tables else schema.empty_table()


def pairs_array(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    return np.stack([np.asarray(src, dtype=np.int64), np.asarray(dst, dtype=np.int64)], axis=1).reshape(-1, 2)


def best_per_frame(src: np.ndarray, dst: np.ndarray, score: np.ndarray, passed: np.ndarray,
                   mutual: bool = False) -> np.ndarray:
    """(K,) bool: the passing pairs that are the best-scoring passing pair of their src or of their dst
    (mutual: of both).

    A panorama pair fixes the direction of the translation but not its length, so the frames 5-10 m
    along the street from a revisit pass the inlier test too; the one with the most inliers is the
    closest view of the place."""
    src, dst = np.asarray(src, np.int64), np.asarray(dst, np.int64)
    score = np.where(np.asarray(passed, bool), np.asarray(score, np.float64), -np.inf)
    if len(src) == 0:
        return np.zeros(0, dtype=bool)
    frame = np.concatenate([src, dst])  # each pair under both of its frames
    pair = np.concatenate([np.arange(len(src)), np.arange(len(src))])
    both = np.concatenate([score, score])
    order = np.lexsort((pair, -both, frame))  # per frame: best score first, ties by pair order
    first = order[np.r_[True, frame[order][1:] != frame[order][:-1]]]
    times_best = np.bincount(pair[first], minlength=len(src))
    keep = times_best >= (2 if mutual else 1)
    return keep & np.isfinite(score)
