"""Bench: the consistency check's time and verdicts against one of its settings, on finished runs: GNC's
graduation factor (posegraph.GNC_MU_STEP, --vary mu_step), the chi-square inlier bound
(consistency.probability, --vary probability) or the least-squares solve in time order besides the one from
GNC's end (posegraph._chronological, --vary chronological --values 0 1).

For each run folder given, the consistency stage's inputs are read from the run's cache (the last epoch's
merged decisions, its odometry) and the check is run with each value in --values, in turn, --repeats
times (the fastest counts). Reported per run and value: seconds, consistent closures, verdicts that differ
from the first value's, the RMS distance between the two optimised trajectories (after a rigid alignment),
and, where the run has ground truth (export/frames.parquet gt_*), the consistent closures' correctness (2D
laser: relative pose within 1 m of the ground truth's; otherwise the two frames within 3 m) and the
optimised trajectory's ATE.

  .venv/bin/python bench/bench_consistency_speed.py RUN [RUN ...] [--vary mu_step --values 1.4 2.0] [--out FILE]
  .venv/bin/python bench/bench_consistency_speed.py RUN [RUN ...] --vary probability --values 0.99 0.95 \
      --out bench/results/consistency_probability.json
  .venv/bin/python bench/bench_consistency_speed.py RUN [RUN ...] --vary chronological --values 0 1 \
      --out bench/results/consistency_chronological.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from bench.common import cache_entry, ground_truth_poses, machine  # noqa: E402

from stages import consistency  # noqa: E402
from stages.geometry.posegraph import ate_rigid  # noqa: E402
from stages.geometry.se3 import planar_pose_error  # noqa: E402

RESULTS = REPO / "bench" / "results"


def bench_run(run: Path, vary: str, values: list[float], repeats: int) -> dict:
    cfg = json.loads((cache_entry(run, "consistency") / "manifest.json").read_text())["conf"]["consistency"]
    inputs = {"frames": cache_entry(run, "ingest"), "calibration": cache_entry(run, "calibrate"),
              "labels": cache_entry(run, "merge")}
    graph = consistency.graph_inputs(cfg, inputs)
    truth = ground_truth_poses(run)
    correct = None
    if truth is not None:
        src, dst = graph["src"], graph["dst"]
        if graph["dof"] == 3 and not graph["panorama"]:
            t_err, _ = planar_pose_error(graph["relative"], np.linalg.inv(truth[src]) @ truth[dst])
            correct = t_err <= 1.0
        else:
            correct = np.linalg.norm(truth[src, :3, 3] - truth[dst, :3, 3], axis=1) <= 3.0
    rows, first = [], None
    for value in values:
        seconds = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            if vary == "mu_step":
                result = consistency.check(cfg, graph, mu_step=value)
            elif vary == "chronological":  # 0 = least squares from GNC's end alone, 1 = also in time order
                result = consistency.check(cfg, graph, chronological=bool(value))
            else:
                result = consistency.check({**cfg, vary: value}, graph)
            seconds.append(time.perf_counter() - t0)
        row = {vary: value, "seconds": round(min(seconds), 3), "consistent": int(result.consistent.sum())}
        if first is None:
            first = result
        row["verdicts_differing"] = int((result.consistent != first.consistent).sum())
        # after a rigid alignment: a frame tied to the rest by a gap's loose step only turns the whole chain
        row["trajectory_difference_m"] = round(ate_rigid(result.poses, first.poses), 4)
        if correct is not None:
            kept = result.consistent
            row["consistent_correct"] = round(float(correct[kept].mean()), 4) if kept.any() else None
            row["consistent_wrong"] = int((kept & ~correct).sum())
            row["correct_rejected"] = int((~kept & correct).sum())
            row["ate_optimized_m"] = round(ate_rigid(result.poses, truth), 3)
        rows.append(row)
        print(run.name, json.dumps(row), flush=True)
    return {"run": run.name, "frames": len(graph["runs"]), "closures": int(len(graph["src"])), "dof": graph["dof"],
            "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--vary", choices=("mu_step", "probability", "chronological"), default="mu_step")
    parser.add_argument("--values", type=float, nargs="+", default=[1.4, 2.0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS / "consistency_speed.json")
    args = parser.parse_args()
    results = [bench_run(run, args.vary, args.values, args.repeats) for run in args.runs]
    args.out.write_text(json.dumps({"machine": machine(), "runs": results}, indent=2) + "\n")
    print("wrote", args.out)


if __name__ == "__main__":
    main()
