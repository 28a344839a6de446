"""Verified-graph figures of finished runs on the CARMEN logs: precision of verified edges at 1 m (and 3 m),
i.e. the two frames lie within 1 m; pose precision, i.e. the edge's relative pose is within 1 m (and within
0.3 m / 3 degrees) of the corrected poses'; revisit coverage as evaluate computes it (ground-truth
neighbours within evaluate.radius = 3 m, |i - j| > 30); the ATE of export/poses_odometry.txt and
export/poses_optimized.txt against the corrected poses (rigid alignment, no scale; issue 15).

  .venv/bin/python bench/carmen_runs.py RUN_DIR [RUN_DIR ...]
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run_figures(run: Path) -> dict:
    from bench.common import ground_truth_poses
    from stages.evaluation.metrics import edge_precision, ground_truth_neighbours, revisit_coverage
    from stages.geometry.posegraph import ate_rigid
    from stages.geometry.se3 import planar_pose_error
    from stages.io.textfiles import read_pose_file

    frames = pq.read_table(run / "export" / "frames.parquet")
    poses = ground_truth_poses(run)
    positions = poses[:, :3, 3]
    runs = frames.column("run").to_numpy() if "run" in frames.column_names else None
    edges = pq.read_table(run / "export" / "edges.parquet")
    ver = edges.filter(pc.equal(edges.column("kind"), "verified"))
    pairs = np.stack([ver.column("src").to_numpy(), ver.column("dst").to_numpy()], axis=1).reshape(-1, 2)
    gt = ground_truth_neighbours(positions, 3.0, 30, runs)
    rel = np.array(ver.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    t_err, r_err = planar_pose_error(rel, np.linalg.inv(poses[pairs[:, 0]]) @ poses[pairs[:, 1]])
    out = {"run": str(run), "frames": len(positions), "verified_edges": int(len(pairs)),
           "precision_1m": edge_precision(pairs, positions, 1.0)["precision"],
           "precision_3m": edge_precision(pairs, positions, 3.0)["precision"],
           "pose_within_1m": float((t_err <= 1.0).mean()) if len(pairs) else None,
           "pose_within_0.3m_3deg": float(((t_err <= 0.3) & (r_err <= 3.0)).mean()) if len(pairs) else None,
           "revisit_coverage": revisit_coverage(pairs, *gt)}
    if "consistent" in ver.column_names:
        keep = np.asarray(ver.column("consistent").to_pylist(), dtype=object) != False  # noqa: E712 (None = unchecked)
        out["verified_consistent_edges"] = int(keep.sum())
        out["precision_1m_consistent"] = edge_precision(pairs[keep], positions, 1.0)["precision"]
        out["pose_within_1m_consistent"] = float((t_err[keep] <= 1.0).mean()) if keep.any() else None
        out["revisit_coverage_consistent"] = revisit_coverage(pairs[keep], *gt)
    for name in ("odometry", "optimized"):
        path = run / "export" / f"poses_{name}.txt"
        if path.is_file():
            out[f"ate_{name}"] = round(ate_rigid(read_pose_file(path), poses), 3)
    return out


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print(json.dumps(run_figures(Path(arg))))
