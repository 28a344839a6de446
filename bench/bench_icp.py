"""Throughput of LiDAR pair verification (Scan Context seeds + register_lidar_pair).

Pairs: every ordered pair of the six shared KITTI scans (synthetic streets when they are absent), the
source turned by a random yaw (any heading) and shifted by up to 2 m, so the truth of each pair is known
and the yaw search is exercised. Measures one process with one thread, then joblib with 2 processes.

    cd /work/main && /tmp/v1/bin/python bench/bench_icp.py [--voxel 0.75 1.0 1.5] [--repeats 3]

Clouds are prepared like ingest with the pipeline.toml defaults (1-50 m crop, voxel, normals r = 2 m).

Writes bench/results/icp.json.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before open3d loads: one thread per process

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import machine  # noqa: E402
from stages.geometry.icp import register_lidar_pair, yaw_seeds_from_scan_context  # noqa: E402
from stages.geometry.scancontext import scan_context  # noqa: E402

KITTI = ROOT.parent / "shared" / "data" / "kitti00_scans"


# like ingest with the pipeline.toml defaults: range crop, voxel grid, normals (radius 2 m, 20 neighbours)
MIN_RANGE, MAX_RANGE, NORMAL_RADIUS, NORMAL_MAX_NN = 1.0, 50.0, 2.0, 20


def downsample(points: np.ndarray, voxel: float):
    ranges = np.linalg.norm(points[:, :2], axis=1)
    points = points[(ranges >= MIN_RANGE) & (ranges <= MAX_RANGE)]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64))).voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=max(NORMAL_RADIUS, 2 * voxel),
                                                                max_nn=NORMAL_MAX_NN))
    return np.asarray(cloud.points, np.float32), np.asarray(cloud.normals, np.float32)


def synthetic_street(rng: np.random.Generator) -> np.ndarray:
    """Ground, two facades with gaps and some poles/cars: a KITTI-like shape without the data."""
    ground = np.c_[rng.uniform(-40, 40, (30000, 2)), rng.normal(-1.7, 0.02, 30000)]
    facades = []
    for side in (-8.0, 9.0):
        x = rng.uniform(-40, 40, 20000)
        x = x[np.sin(x / 3.0) < 0.6]
        facades.append(np.c_[x, side + rng.normal(0, 0.05, len(x)), rng.uniform(-1.7, 6, len(x))])
    objects = []
    for centre in rng.uniform(-30, 30, (20, 2)):
        size = rng.uniform(0.3, 2.0, 3)
        objects.append(centre.tolist() + [0.0] + rng.uniform(-1, 1, (800, 3)) * size + [0, 0, -1.7 + size[2]])
    return np.vstack([ground, *facades, *objects]).astype(np.float32)


def load_clouds(voxel: float) -> tuple[list, str]:
    if KITTI.exists():
        scans = sorted(KITTI.glob("*.bin"))
        raw = [np.fromfile(p, np.float32).reshape(-1, 4)[:, :3] for p in scans]
        return [downsample(r, voxel) for r in raw], f"KITTI 00 frames 0-{len(raw) - 1} ({KITTI})"
    rng = np.random.default_rng(0)
    street = synthetic_street(rng)
    clouds = [downsample(street - np.float32([0.8 * i, 0, 0]), voxel) for i in range(6)]
    return clouds, "synthetic street (shared KITTI scans absent)"


def make_pairs(clouds, seed: int = 0):
    """(src points, src normals, dst points, dst normals, truth) with truth mapping SRC into DST."""
    rng = np.random.default_rng(seed)
    pairs = []
    for i in range(len(clouds)):
        for j in range(len(clouds)):
            if i == j:
                continue
            yaw = rng.uniform(-math.pi, math.pi)
            shift = np.r_[rng.uniform(-2, 2, 2), 0.0]
            turn = np.eye(4)
            turn[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
            turn[:3, 3] = shift
            # src = frame i seen by a sensor turned by `turn`: p_src = inv(turn) @ p_i
            inverse = np.linalg.inv(turn)
            points, normals = clouds[i]
            src = ((points @ inverse[:3, :3].T + inverse[:3, 3]).astype(np.float32),
                   (normals @ inverse[:3, :3].T).astype(np.float32))
            pairs.append((src[0], src[1], clouds[j][0], clouds[j][1], (i, j, turn)))
    return pairs


def verify_pairs(pairs) -> list[tuple[bool, float, np.ndarray]]:
    """What a verify worker does per pair: Scan Contexts, seeds, ICP."""
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    out = []
    for src_xyz, src_n, dst_xyz, dst_n, _ in pairs:
        seeds = yaw_seeds_from_scan_context(scan_context(src_xyz), scan_context(dst_xyz))
        result = register_lidar_pair(src_xyz, src_n, dst_xyz, dst_n, seeds)
        out.append((result["ok"], result["fitness"], result["transform"]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--voxel", type=float, nargs="+", default=[0.75, 1.0, 1.5])
    parser.add_argument("--repeats", type=int, default=3, help="passes over the pair list per measurement")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "icp.json")
    args = parser.parse_args()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    from joblib import Parallel, delayed

    report = {"machine": {**machine(), "time_utc": time.strftime("%H:%M", time.gmtime()),
                          "open3d": o3d.__version__, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")},
              "runs": []}
    for voxel in args.voxel:
        clouds, source = load_clouds(voxel)
        pairs = make_pairs(clouds)
        verify_pairs(pairs[:2])  # warm-up

        per_pair, per_pair_cpu, results = [], [], []
        load_before = os.getloadavg()[0]
        start, process_start = time.perf_counter(), time.process_time()
        for _ in range(args.repeats):
            for pair in pairs:
                t0, c0 = time.perf_counter(), time.thread_time()
                results.extend(verify_pairs([pair]))
                per_pair_cpu.append(time.thread_time() - c0)
                per_pair.append(time.perf_counter() - t0)
        single_s = time.perf_counter() - start
        # every thread of the process: open3d may run threads of its own beside the calling one
        single_process_cpu_s = time.process_time() - process_start
        count = len(per_pair)

        chunks = [pairs[k::8] for k in range(8)]  # a verify stage hands each worker a chunk of pairs
        with Parallel(n_jobs=2, backend="loky") as parallel:
            parallel(delayed(verify_pairs)(c[:1]) for c in chunks[:2])  # start and warm the workers
            start = time.perf_counter()
            for _ in range(args.repeats):
                parallel(delayed(verify_pairs)(c) for c in chunks)
            parallel_s = time.perf_counter() - start

        # Accuracy: the turn the bench added must come out on top of the unturned pair's own estimate
        # (the shared KITTI poses disagree with these scans by ~0.15 m/frame, so they are no truth here).
        unturned = {(i, j): verify_pairs([(*clouds[i], *clouds[j], None)])[0][2]
                    for i, j, _ in (p[4] for p in pairs)}
        good = 0
        for (ok, _, transform), pair in zip(results[: len(pairs)], pairs):
            i, j, turn = pair[4]
            delta = np.linalg.inv(unturned[(i, j)] @ turn) @ transform
            angle = math.degrees(math.acos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
            good += bool(ok and np.linalg.norm(delta[:3, 3]) < 0.1 and angle < 2.0)
        sizes = [len(c[0]) for c in clouds]
        run = {
            "data": source, "voxel_m": voxel, "range_m": [MIN_RANGE, MAX_RANGE],
            "points_per_cloud": {"min": min(sizes), "max": max(sizes)},
            "pairs": count,
            "single_thread": {"pairs_per_s": round(count / single_s, 1),
                              "ms_per_pair_median": round(1000 * float(np.median(per_pair)), 2),
                              "ms_per_pair_p90": round(1000 * float(np.percentile(per_pair, 90)), 2),
                              # CPU time of the calling thread alone (cores_busy: all of the process's threads)
                              "cpu_ms_per_pair_median": round(1000 * float(np.median(per_pair_cpu)), 2),
                              "cpu_ms_per_pair_mean": round(1000 * float(np.mean(per_pair_cpu)), 2),
                              "cores_busy": round(single_process_cpu_s / single_s, 2)},
            "joblib_2_processes": {"pairs_per_s": round(count / parallel_s, 1)},
            "turn_recovered_within_0.1m_2deg": f"{good}/{len(pairs)}",
            "load_average_1min": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
        }
        report["runs"].append(run)
        print(json.dumps(run))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
