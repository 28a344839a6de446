"""Bench: odometry + a robust pose-graph check of loop closures on the four real CARMEN logs.

Per log (ground truth = the logs' corrected poses, used only to build and score the closures):
- odometry sources:
  log            the log's own odometry (FLASER odom_x odom_y odom_theta). In these "-corrected" logs it is
                 the corrected pose itself (checked and reported as odom_equals_corrected), so its ATE is ~0:
                 it tests the closure check, not the ATE target.
  drifted        the log's own motion with wheel-odometry-like error added: per step translation noise
                 2 % of the step + 1 cm, heading noise 0.3 deg, a 1 % scale error and a heading bias of
                 0.05 deg per step (seeded; steps are ~1 m). The ATE target is measured on it.
  drifted-strong the same with a heading bias of 0.2 deg per step.
  registrations@RUNS  the chained i -> i+1 (.. i+5 when it failed) registrations of a pipeline run's
                 calibrate stage (real 2D-laser ICP of consecutive scans), when RUNS/<log> exists (--runs);
                 frames without any usable registration are unknown steps (weak_steps).
- closure sets:
  synthetic      true pairs (<= 1 m apart, > 50 frames apart; per frame the nearest later one) with their true
                 relative pose plus noise (0.1 m, 1 deg), mixed with false ones (>= 5 m apart, claiming
                 "same place": translation ~0.3 m, the true heading change +- 3 deg): half alone, half in
                 streaks of 5 consecutive pairs sharing one wrong offset (mutually consistent aliasing).
  pipeline@RUNS  the verified edges of that pipeline run.
- a closure is correct when its relative pose puts dst within 1 m and 10 degrees of where the corrected poses
  put it (rows also give the shares under the 1 m test alone: *_1m_only).

Reported per log, odometry, closure set and method: share of accepted closures that are correct, share of
correct ones rejected, ATE (rigid alignment, no scale) of the odometry and of the optimised trajectory,
seconds. Writes bench/results/consistency.json.

  .venv/bin/python bench/bench_consistency.py [--runs RUNS ...] [--logs fhw aces ...]
  (RUNS/<log>: `tfvpr-pipeline run shared/data/carmen/<log>-corrected.log.gz --out RUNS/<log>`)
"""
from __future__ import annotations

import argparse
import gzip
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import RESULTS, cache_entry, machine  # noqa: E402
from stages.geometry.posegraph import (METHODS, Noise, ate_rigid, chain_odometry, check_closures,  # noqa: E402
                                       relative_to_first, se2)

DATA = ROOT.parent / "shared" / "data" / "carmen"
LOGS = ("fhw", "aces", "csail", "freiburg-campus")
CORRECT_M = 1.0
CORRECT_DEG = 10.0  # a closure with the right place but a heading off by more (e.g. a 180 degree flip) is wrong
TRUE_MAX_M, FALSE_MIN_M, FALSE_MAX_M, MIN_FRAME_GAP = 1.0, 5.0, 30.0, 50
FALSE_SHARE = 0.3  # false closures per true one
STREAK = 5


def read_flaser_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(corrected (N,3), odometry (N,3)) x y theta of every FLASER line."""
    corrected, odom = [], []
    for line in gzip.open(path, "rt"):
        tok = line.split()
        if not tok or tok[0] != "FLASER":
            continue
        n = int(tok[1])
        vals = [float(t) for t in tok[n + 2: n + 8]]
        corrected.append(vals[:3])
        odom.append(vals[3:])
    return np.array(corrected), np.array(odom)


def to_poses(xyt: np.ndarray) -> np.ndarray:
    return np.stack([se2(x, y, t) for x, y, t in xyt])


def drifted_odometry(gt: np.ndarray, rng, bias_deg: float) -> np.ndarray:
    steps = np.linalg.inv(gt[:-1]) @ gt[1:]
    out = [np.eye(4)]
    for s in steps:
        length = float(np.hypot(s[0, 3], s[1, 3]))
        yaw = math.atan2(s[1, 0], s[0, 0])
        sigma = 0.02 * length + 0.01
        noisy = se2(1.01 * s[0, 3] + rng.normal(0, sigma), 1.01 * s[1, 3] + rng.normal(0, sigma),
                    yaw + math.radians(bias_deg) + rng.normal(0, math.radians(0.3)))
        out.append(out[-1] @ noisy)
    return np.stack(out)


def synthetic_closures(gt: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(gt)
    xy = gt[:, :2, 3]
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    gap = np.abs(np.arange(n)[:, None] - np.arange(n)[None])
    src, dst, rel = [], [], []
    for i in range(n):
        js = np.flatnonzero((d[i] <= TRUE_MAX_M) & (np.arange(n) > i + MIN_FRAME_GAP))
        if len(js):
            j = int(js[np.argmin(d[i, js])])
            noise = se2(rng.normal(0, 0.1), rng.normal(0, 0.1), rng.normal(0, math.radians(1)))
            src.append(i), dst.append(j), rel.append(np.linalg.inv(gt[i]) @ gt[j] @ noise)
    n_true = len(src)
    far = np.argwhere((d >= FALSE_MIN_M) & (d <= FALSE_MAX_M) & (gap > MIN_FRAME_GAP))
    far = far[far[:, 0] < far[:, 1] - STREAK]
    far = far[far[:, 1] < n - STREAK]
    n_false = int(round(FALSE_SHARE * n_true))
    made = 0
    while made < n_false and len(far):
        i, j = far[rng.integers(len(far))]
        yaw = math.atan2((np.linalg.inv(gt[i]) @ gt[j])[1, 0], (np.linalg.inv(gt[i]) @ gt[j])[0, 0])
        claim = se2(rng.normal(0, 0.3), rng.normal(0, 0.3), yaw + rng.normal(0, math.radians(3)))
        if made < n_false // 2:  # alone
            src.append(int(i)), dst.append(int(j)), rel.append(claim)
            made += 1
            continue
        W = gt[i] @ claim @ np.linalg.inv(gt[j])  # one wrong world offset shared by the streak
        for m in range(min(STREAK, n_false - made)):
            noise = se2(rng.normal(0, 0.1), rng.normal(0, 0.1), rng.normal(0, math.radians(1)))
            src.append(int(i + m)), dst.append(int(j + m))
            rel.append(np.linalg.inv(gt[i + m]) @ W @ gt[j + m] @ noise)
            made += 1
    return np.array(src), np.array(dst), np.stack(rel)


def correct_mask(gt: np.ndarray, src, dst, rel, max_deg: float = CORRECT_DEG) -> np.ndarray:
    err = np.linalg.inv(rel) @ np.linalg.inv(gt[src]) @ gt[dst]
    heading = np.degrees(np.abs(np.arctan2(err[:, 1, 0], err[:, 0, 0])))
    return (np.linalg.norm(err[:, :2, 3], axis=1) <= CORRECT_M) & (heading <= max_deg)


def pipeline_run(runs: Path, log: str):
    """(temporal checks table, verified edges (src, dst, rel)) of a finished run, or None."""
    if not (runs / log / "export" / "edges.parquet").is_file():
        return None
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    checks = sorted((runs / log / "cache" / "calibrate").glob("*/temporal_checks.parquet"))
    edges = pq.read_table(runs / log / "export" / "edges.parquet")
    v = edges.filter(pc.equal(edges["kind"], "verified"))
    rel = np.array(v["relative_pose"].to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    return (pq.read_table(checks[-1]) if checks else None,
            (v["src"].to_numpy(), v["dst"].to_numpy(), rel))


def run_ground_truth(run_dir: Path) -> np.ndarray:
    """(N, 4, 4) corrected poses of the run's own frames (export/frames.parquet), relative to the first."""
    import pyarrow.parquet as pq

    frames = pq.read_table(run_dir / "export" / "frames.parquet")
    xyt = np.stack([frames[c].to_numpy(zero_copy_only=False) for c in ("gt_x", "gt_y", "gt_yaw")], axis=1)
    return relative_to_first(to_poses(xyt))


def registration_odometry(checks, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The chained registrations of calibrate's temporal checks (poses, frames without a usable edge)."""
    rel = np.array(checks["relative_pose"].to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    return chain_odometry(n, checks["src"].to_numpy(), checks["dst"].to_numpy(), rel,
                          checks["ok"].to_numpy(zero_copy_only=False))


def thinned_run_rows(log: str, runs: Path, gt: np.ndarray, checks, verified, noise: Noise,
                     methods: list[str]) -> list[dict]:
    """Rows of a run whose frames are a thinned subset of the log: its verified closures against its own
    frames' corrected poses, with the chained registrations and with drifted odometry made from those poses
    (the log's own odometry equals them in these corrected logs)."""
    rng = np.random.default_rng(0)
    sources, weak = {"drifted": relative_to_first(drifted_odometry(gt, rng, 0.05))}, {}
    if checks is not None:
        poses, gaps = registration_odometry(checks, len(gt))
        sources[f"registrations@{runs.name}"], weak[f"registrations@{runs.name}"] = poses, gaps[1:]
    return closure_rows(log, gt, sources, weak, {f"pipeline@{runs.name}": verified}, noise, methods,
                        {"odom_equals_corrected": None, "thinned_run": True})


def closure_rows(log: str, gt: np.ndarray, sources: dict, weak: dict, closure_sets: dict, noise: Noise,
                 methods: list[str], extra: dict) -> list[dict]:
    """One row per odometry source x closure set x method: the check's kept closures scored against gt."""
    rows = []
    for sname, odo in sources.items():
        ate_odo = ate_rigid(odo, gt)
        for cname, (src, dst, rel) in closure_sets.items():
            correct = correct_mask(gt, src, dst, rel)
            correct_1m = correct_mask(gt, src, dst, rel, max_deg=180.0)
            for method in methods:
                t0 = time.perf_counter()
                res = check_closures(odo, src, dst, rel, noise=noise, dof=3, method=method,
                                     weak_steps=weak.get(sname))
                seconds = time.perf_counter() - t0
                rows.append({"log": log, "frames": len(gt), "odometry": sname, "closures_set": cname,
                             "method": method, **score(res.consistent, correct),
                             **{f"{k}_1m_only": v for k, v in score(res.consistent, correct_1m).items()
                                if k in ("correct", "accepted_correct_share", "correct_rejected_share")},
                             "ate_odometry_m": round(ate_odo, 3),
                             "ate_optimised_m": round(ate_rigid(res.poses, gt), 3), "seconds": round(seconds, 3),
                             **extra,
                             "frames_without_registration": int(weak[sname].sum()) if sname in weak else None})
                print(json.dumps(rows[-1]))
    return rows


def stage_timing(run_dir: Path) -> dict:
    """The consistency stage itself (default config) on a finished run's ingest / calibrate / last merge
    entries: seconds, against the 2,000-frame run of bench/results/scaling.json."""
    import logging
    import tempfile
    from types import SimpleNamespace

    from schemas.config import ConsistencyConfig
    from stages import consistency

    inputs = {"frames": cache_entry(run_dir, "ingest"), "calibration": cache_entry(run_dir, "calibrate"),
              "labels": cache_entry(run_dir, "merge")}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = consistency.main({"consistency": ConsistencyConfig().model_dump()}, inputs, Path(tmp),
                                   SimpleNamespace(log=logging.getLogger("bench")))
        seconds = time.perf_counter() - t0
    scaling = json.loads((RESULTS / "scaling.json").read_text())
    ref = next(r for r in scaling["runs"] if r["frames"] == 2000)
    return {"run": str(run_dir), "stage_seconds": round(seconds, 2), "summary": summary,
            "reference_run_frames": ref["frames"], "reference_run_seconds": ref["seconds"],
            "share_of_reference_run": round(seconds / ref["seconds"], 4)}


def score(consistent, correct) -> dict:
    acc = consistent.sum()
    return {"closures": int(len(correct)), "correct": int(correct.sum()), "accepted": int(acc),
            "accepted_correct_share": float((consistent & correct).sum() / acc) if acc else None,
            "correct_rejected_share": float((~consistent & correct).sum() / correct.sum()) if correct.sum() else None}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--logs", nargs="+", default=list(LOGS))
    parser.add_argument("--runs", type=Path, nargs="*", default=[],
                        help="folders with pipeline runs RUNS/<log> (each: registrations@RUNS, pipeline@RUNS)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS))
    parser.add_argument("--sources", nargs="+", default=None, help="odometry sources to run (default: all)")
    parser.add_argument("--out", type=Path, default=RESULTS / "consistency.json")
    parser.add_argument("--stage-runs", type=Path, nargs="*", default=[],
                        help="finished runs to time the consistency stage on (e.g. RUNS/freiburg-campus)")
    args = parser.parse_args()
    noise = Noise()
    rows = []
    for log in args.logs:
        path = DATA / f"{log}-corrected.log.gz"
        if not path.is_file():
            print(f"skip {log}: {path} absent")
            continue
        rng = np.random.default_rng(0)
        corrected, odom = read_flaser_poses(path)
        gt = relative_to_first(to_poses(corrected))
        sources = {"log": relative_to_first(to_poses(odom)),
                   "drifted": relative_to_first(drifted_odometry(gt, rng, 0.05)),
                   "drifted-strong": relative_to_first(drifted_odometry(gt, rng, 0.2))}
        weak = {}
        closure_sets = {"synthetic": synthetic_closures(gt, rng)}
        for runs in args.runs:
            run = pipeline_run(runs, log)
            if run is None:
                continue
            checks, verified = run
            run_gt = run_ground_truth(runs / log)
            if len(run_gt) != len(gt):  # ingest thinned the log (ingest.min_spacing): its frames are not the
                rows += thinned_run_rows(log, runs, run_gt, checks, verified, noise, args.methods)  # log's lines
                continue
            if checks is not None:
                poses, gaps = registration_odometry(checks, len(gt))
                sources[f"registrations@{runs.name}"] = poses
                weak[f"registrations@{runs.name}"] = gaps[1:]
                print(f"{log}: registrations@{runs.name}: {int(gaps.sum())} frames without a usable edge")
            closure_sets[f"pipeline@{runs.name}"] = verified
        equal = bool(np.allclose(corrected, odom))
        chosen = {k: v for k, v in sources.items() if not args.sources or k in args.sources}
        rows += closure_rows(log, gt, chosen, weak, closure_sets, noise, args.methods, {"odom_equals_corrected": equal})
    timings = []
    for run_dir in args.stage_runs:
        timings.append(stage_timing(run_dir))
        print(json.dumps(timings[-1]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": machine(), "noise": noise.__dict__, "command": sys.argv,
                                    "rows": rows, "stage_timing": timings}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
