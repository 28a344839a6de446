"""3D LiDAR verification, offline on a finished run: scan or local submap as the target, Scan Context or
MapClosures-style seeds (issue 14 item 4).

Takes a finished LiDAR run (e.g. one of bench_quality.py's) whose dataset has ground-truth poses. The
pairs are that run's candidates of every epoch: the true ones (frames within 3 m) and a seeded sample of
the false ones, the kind retrieval really proposes. Each check is scored as verify scores it (ICP fitness,
RMSE <= verify.max_rmse, translation <= verify.max_translation) and judged against its own mirror-null
threshold (calibrate's 1,000 null pairs, scored by the same check), so every row is what verify would
accept. Submaps are built from the run's own temporal registrations as calibrate builds them.

    python bench/bench_lidar_checks.py runs/bench/quality-reverse-700-tfvpr [--false 1000] [--checks ...]

Checks are TARGET/SEED: target scan | submap; seed sc (Scan Context yaw seeds, the default), bev (density
image + ORB + 2D RANSAC, stages/geometry/bev_seed.py: heading and translation), sc+bev (both tried), sc+bevmap
(both, the density images of both frames' submaps). Every check is one direction (verify's confirmation the
other way is left out). Writes bench/results/lidar_checks_<--name or the run folder's name>.json.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path
from statistics import NormalDist

import numpy as np
import open3d as o3d
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stages.calibrate import normal_fit, write_lidar_submaps  # noqa: E402
from stages.geometry.bev_seed import bev_orb_seed  # noqa: E402
from stages.geometry.icp import PreparedCloud, register_prepared, yaw_seeds_from_scan_context  # noqa: E402
from stages.geometry.paircheck import FrameStore  # noqa: E402
from stages.geometry.paircheck2d import NULL_NEAR_WINDOW, NULL_SEED, null_pairs  # noqa: E402

CHECKS = ["scan/sc", "submap/sc", "submap/bev", "submap/sc+bev", "submap/sc+bevmap"]
BEV_RESOLUTION = 0.5  # metres per density-image cell (MapClosures' default)
MIRROR = np.array([1.0, -1.0, 1.0], np.float32)


def auc(positive: np.ndarray, negative: np.ndarray) -> float:
    from scipy.stats import rankdata

    if len(positive) == 0 or len(negative) == 0:
        return float("nan")
    ranks = rankdata(np.r_[positive, negative])
    return float((ranks[:len(positive)].sum() - len(positive) * (len(positive) + 1) / 2) / (len(positive) * len(negative)))


class Checker:
    """verify's LiDAR check of (a, b), b registered into a, for one TARGET/SEED combination."""

    def __init__(self, store: FrameStore, verify_cfg: dict, check: str):
        self.store, self.cfg = store, verify_cfg
        self.target, self.seed = check.split("/")
        self.scans: dict = {}
        self.submaps: dict = {}

    def scan(self, i: int, mirror: bool = False):
        if (i, mirror) not in self.scans:
            xyz, normals, sc = self.store.frame(i)
            if mirror:
                xyz, normals, sc = xyz * MIRROR, normals * MIRROR, np.ascontiguousarray(sc[:, ::-1])
            self.scans[i, mirror] = (PreparedCloud(xyz, normals), sc, xyz)
        return self.scans[i, mirror]

    def submap(self, i: int, mirror: bool = False):
        if (i, mirror) not in self.submaps:
            xyz, normals = self.store.submap(i)
            if mirror:
                xyz, normals = xyz * MIRROR, normals * MIRROR
            self.submaps[i, mirror] = (PreparedCloud(xyz, normals), xyz)
        return self.submaps[i, mirror]

    def __call__(self, a: int, b: int, mirror: bool = False) -> dict:
        source, sc_b, xyz_b = self.scan(b, mirror)
        target, sc_a, xyz_a = self.scan(a)
        if self.target == "submap" and abs(b - a) > self.store.submap_span:
            target, xyz_a = self.submap(a)
        yaw_seeds = yaw_seeds_from_scan_context(sc_b, sc_a, extra=1) if "sc" in self.seed else []
        transform_seeds, inliers = (), 0
        if "bev" in self.seed:
            seen_b = self.submap(b, mirror)[1] if self.seed.endswith("bevmap") else xyz_b
            start, inliers = bev_orb_seed(seen_b, xyz_a, BEV_RESOLUTION, seed=a * 1_000_003 + b)
            transform_seeds = (start,)
        res = register_prepared(source, target, yaw_seeds, max_correspondence=self.cfg["max_correspondence"],
                                iterations=self.cfg["icp_iterations"], min_points=self.cfg["min_points"],
                                transform_seeds=transform_seeds)
        transform = np.asarray(res["transform"])
        passes = bool(res["ok"] and res["rmse"] <= self.cfg["max_rmse"]
                      and np.linalg.norm(transform[:3, 3]) <= self.cfg["max_translation"])
        return {"score": res["fitness"] if res["ok"] else 0.0, "passes": passes, "transform": transform,
                "inliers": inliers}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--false", type=int, default=1000, help="false candidates sampled (seeded)")
    parser.add_argument("--checks", nargs="+", default=CHECKS)
    parser.add_argument("--radius", type=float, default=3.0, help="metres: a candidate within it is true")
    parser.add_argument("--name", default=None, help="results file suffix (default: the run folder's name)")
    args = parser.parse_args()
    o3d.utility.set_max_threads(1)
    run = args.run
    conf = json.loads((run / "run.json").read_text())["config"]
    from schemas.config import IngestConfig, VerifyConfig

    # a run made before a key existed ran with its default
    verify_cfg = {**VerifyConfig().model_dump(), **conf["verify"]}
    ingest_cfg = {**IngestConfig().model_dump(), **conf["ingest"]}
    frames_dir = next((run / "cache" / "ingest").glob("*/"))
    calibration = next(p for p in (run / "cache" / "calibrate").glob("*/") if not p.name.endswith(".partial"))
    frames = pq.read_table(frames_dir / "frames.parquet").to_pandas()
    xy = frames[["gt_x", "gt_y"]].to_numpy()
    poses = np.load(frames_dir / "poses.npy")
    store = FrameStore(frames_dir)
    work = Path(tempfile.mkdtemp(prefix="lidar-checks-"))
    built = write_lidar_submaps(store, pq.read_table(calibration / "temporal_checks.parquet"), verify_cfg,
                                ingest_cfg, work)
    store.with_submaps(work, int(verify_cfg["lidar_submap_max_frames"]))

    import pandas as pd

    candidates = pd.concat([pq.read_table(p, columns=["src", "dst"]).to_pandas()
                            for p in sorted((run / "cache" / "verify").glob("*/verified.parquet"))]).drop_duplicates()
    distance = np.linalg.norm(xy[candidates.src] - xy[candidates.dst], axis=1)
    true = candidates[distance <= args.radius]
    false = candidates[distance > args.radius]
    false = false.sample(min(args.false, len(false)), random_state=0)
    false_distance = np.linalg.norm(xy[false.src] - xy[false.dst], axis=1)
    null = null_pairs(frames["run"].to_numpy(), NULL_NEAR_WINDOW, int(verify_cfg["null_pairs"]), NULL_SEED, "mirror")
    revisit = _revisit_frames(xy, args.radius)
    report = {"run": str(run), "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                           "load_average_1min": round(os.getloadavg()[0], 2)},
              "candidates": int(len(candidates)), "true": int(len(true)), "false_sampled": int(len(false)),
              "revisit_frames": int(revisit.sum()), "submaps": built, "checks": []}
    print(json.dumps({k: v for k, v in report.items() if k != "checks"}), flush=True)
    rate = float(verify_cfg["false_accept_rate"])
    for check in args.checks:
        checker = Checker(store, verify_cfg, check)
        start, cpu = time.perf_counter(), time.process_time()
        null_scores = np.array([checker(int(a), int(b), mirror=True)["score"] for a, b in null])
        centre, spread = normal_fit(null_scores[null_scores > 0])
        threshold = max(centre + spread * NormalDist().inv_cdf(1 - rate), float(verify_cfg["min_fitness"]))
        res_true = [checker(int(a), int(b)) for a, b in zip(true.src, true.dst)]
        res_false = [checker(int(a), int(b)) for a, b in zip(false.src, false.dst)]
        checks_done = len(null) + len(res_true) + len(res_false)
        cpu_ms = 1000 * (time.process_time() - cpu) / max(checks_done, 1)
        score_true = np.array([r["score"] for r in res_true])
        score_false = np.array([r["score"] for r in res_false])
        accepted_true = (score_true >= threshold) & np.array([r["passes"] for r in res_true], bool)
        accepted_false = (score_false >= threshold) & np.array([r["passes"] for r in res_false], bool)
        pose_error = np.array([np.linalg.norm((np.linalg.inv(np.linalg.inv(poses[a]) @ poses[b]) @ r["transform"])[:3, 3])
                               for (a, b), r in zip(zip(true.src, true.dst), res_true)])
        covered = np.zeros(len(xy), bool)
        covered[true.src.to_numpy()[accepted_true]] = True
        covered[true.dst.to_numpy()[accepted_true]] = True
        row = {"check": check, "null_threshold": round(threshold, 4), "roc_auc": round(auc(score_true, score_false), 4),
               "true_accepted": round(float(accepted_true.mean()), 4) if len(true) else None,
               "false_accepted": round(float(accepted_false.mean()), 4) if len(false) else None,
               "false_accepted_metres": np.round(np.sort(false_distance[accepted_false]), 2).tolist(),
               "revisit_frames_covered": round(float((covered & revisit).sum() / max(revisit.sum(), 1)), 4),
               "accepted_pose_within_0.3m": round(float(np.mean(pose_error[accepted_true] < 0.3)), 4)
               if accepted_true.any() else None,
               "cpu_ms_per_check": round(cpu_ms, 1), "seconds": round(time.perf_counter() - start, 1)}
        if "bev" in check:
            row["ransac_inliers_roc_auc"] = round(auc(np.array([r["inliers"] for r in res_true], float),
                                                      np.array([r["inliers"] for r in res_false], float)), 4)
        report["checks"].append(row)
        print(json.dumps(row), flush=True)
    out = ROOT / "bench" / "results" / f"lidar_checks_{args.name or run.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")


def _revisit_frames(xy: np.ndarray, radius: float, exclude: int = 30) -> np.ndarray:
    """Frames with a ground-truth neighbour within radius more than `exclude` frames away (evaluate's rule)."""
    from scipy.spatial import cKDTree

    out = np.zeros(len(xy), bool)
    for i, near in enumerate(cKDTree(xy).query_ball_point(xy, radius)):
        out[i] = any(abs(j - i) > exclude for j in near)
    return out


if __name__ == "__main__":
    main()
