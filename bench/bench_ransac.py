"""Benchmark panorama verification: pairs/s on one core and with 2 joblib processes, plus accuracy.

Panoramas (1024 x 256, square pixels) are ray-cast views of textured box rooms (the renderer of
tests/test_ransac.py). Pair kinds: same room after a move of 0.2-1.5 m with any heading change
("moved"), pure heading changes (np.roll, "rolled"), and views of different rooms ("unrelated").
Keypoints (1000 per frame) are computed once, as at ingest; only verification is timed.

    python bench/bench_ransac.py                      # writes bench/results/ransac.json
    python bench/bench_ransac.py --pairs 60 --rooms 3 # quicker
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core means one core: no BLAS threads under numpy

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from bench.common import machine  # noqa: E402

import cv2  # noqa: E402
from joblib import Parallel, delayed  # noqa: E402

from stages.geometry.orb import panorama_keypoints  # noqa: E402
from stages.geometry.panorama import verify_panorama_pair  # noqa: E402
from tests.test_ransac import make_room, render_panorama  # noqa: E402

WIDTH, HEIGHT = 1024, 256


def build_frames(n_rooms: int, views_per_room: int, rng: np.random.Generator):
    frames = []  # (room index, position, yaw, image)
    for r in range(n_rooms):
        room = make_room(seed=100 + r)
        for _ in range(views_per_room):
            position = np.array([rng.uniform(-2.5, 2.5), rng.uniform(-1.8, 1.8), rng.uniform(1.2, 1.8)])
            yaw = rng.uniform(-math.pi, math.pi)
            frames.append((r, position, yaw, render_panorama(room, position, yaw, HEIGHT, WIDTH)))
    return frames


def build_pairs(frames, n_pairs: int, rng: np.random.Generator):
    """(kind, index a, features b source, true yaw or None)."""
    pairs = []
    by_room: dict[int, list[int]] = {}
    for i, (room, *_rest) in enumerate(frames):
        by_room.setdefault(room, []).append(i)
    for k in range(n_pairs):
        kind = ("moved", "moved", "rolled", "unrelated")[k % 4]
        if kind == "moved":
            while True:
                members = by_room[int(rng.integers(len(by_room)))]
                a, b = rng.choice(members, size=2, replace=False)
                distance = np.linalg.norm(frames[a][1][:2] - frames[b][1][:2])
                if 0.2 <= distance <= 1.5:
                    break
            pairs.append(("moved", int(a), int(b), frames[b][2] - frames[a][2]))
        elif kind == "rolled":
            a = int(rng.integers(len(frames)))
            pairs.append(("rolled", a, int(rng.integers(1, WIDTH)), None))
        else:
            while True:
                a, b = rng.integers(len(frames), size=2)
                if frames[a][0] != frames[b][0]:
                    break
            pairs.append(("unrelated", int(a), int(b), None))
    return pairs


def verify_chunk(jobs):
    cv2.setNumThreads(1)
    return [verify_panorama_pair(xa, da, xb, db, WIDTH, HEIGHT) for xa, da, xb, db in jobs]


def wrap_deg(angle: float) -> float:
    return abs(math.degrees(math.atan2(math.sin(angle), math.cos(angle))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rooms", type=int, default=4)
    parser.add_argument("--views", type=int, default=12, help="views per room")
    parser.add_argument("--pairs", type=int, default=160)
    parser.add_argument("--features", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the best is reported")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "ransac.json")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)

    frames = build_frames(args.rooms, args.views, rng)
    start = time.perf_counter()
    features = [panorama_keypoints(image, args.features) for *_rest, image in frames]
    keypoint_ms = (time.perf_counter() - start) / len(frames) * 1e3
    pairs = build_pairs(frames, args.pairs, rng)

    jobs, truths = [], []
    for kind, a, b, true_yaw in pairs:
        if kind == "rolled":
            shift = b
            xb, db = panorama_keypoints(np.roll(frames[a][3], shift, axis=1), args.features)
            true_yaw = shift * 2 * math.pi / WIDTH
        else:
            xb, db = features[b]
        jobs.append((*features[a], xb, db))
        truths.append((kind, true_yaw))

    verify_chunk(jobs[:4])  # warm-up (imports, allocator)
    # Best of a few repeats: the machine is shared, and the best run is the least disturbed one.
    walls, cpus = [], []
    for _ in range(args.repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        results = verify_chunk(jobs)
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    wall, cpu = min(walls), min(cpus)

    halves = [jobs[0::2], jobs[1::2]]
    walls2 = []
    with Parallel(n_jobs=2, backend="loky") as parallel:
        parallel(delayed(verify_chunk)(h[:2]) for h in halves)  # start the workers
        for _ in range(args.repeats):
            start = time.perf_counter()
            parallel(delayed(verify_chunk)(h) for h in halves)
            walls2.append(time.perf_counter() - start)
    wall2 = min(walls2)

    report: dict = {
        "image": [HEIGHT, WIDTH], "features_requested": args.features,
        "keypoints_per_frame_mean": float(np.mean([len(f[0]) for f in features])),
        "keypoint_ms_per_frame": round(keypoint_ms, 2),
        "pairs": len(jobs),
        "one_core": {"pairs_per_s_wall": round(len(jobs) / wall, 1), "pairs_per_s_cpu": round(len(jobs) / cpu, 1),
                     "ms_per_pair_wall": round(wall / len(jobs) * 1e3, 2),
                     "pairs_per_s_wall_all_repeats": [round(len(jobs) / w, 1) for w in walls]},
        "two_processes": {"pairs_per_s_wall": round(len(jobs) / wall2, 1),
                          "pairs_per_s_wall_all_repeats": [round(len(jobs) / w, 1) for w in walls2]},
        "machine": {**machine(), "opencv": cv2.__version__, "time_utc": time.strftime("%H:%M", time.gmtime())},
    }
    for kind in ("moved", "rolled", "unrelated"):
        picked = [(r, t) for r, (k, t) in zip(results, truths) if k == kind]
        if not picked:
            continue
        entry = {"pairs": len(picked), "ok_rate": round(float(np.mean([r["ok"] for r, _ in picked])), 3),
                 "inliers_median": float(np.median([r["inliers"] for r, _ in picked])),
                 "matches_median": float(np.median([r["matches"] for r, _ in picked])),
                 "models": {m: sum(r["model"] == m for r, _ in picked)
                            for m in sorted({r["model"] for r, _ in picked})}}
        if kind != "unrelated":
            errors = [wrap_deg(r["yaw"] - t) for r, t in picked if r["ok"]]
            entry["yaw_error_deg_median"] = round(float(np.median(errors)), 3)
            entry["yaw_error_deg_p95"] = round(float(np.percentile(errors, 95)), 3)
            entry["yaw_error_deg_max"] = round(float(np.max(errors)), 3)
        else:
            entry["inliers_max"] = int(max(r["inliers"] for r, _ in picked))
        report[kind] = entry
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
