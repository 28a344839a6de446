"""Embed a second sequence with a run's trained model and query it against the first one (faiss).

The run's own frames (RUN/export/descriptors.npy) are the database; every frame of the second dataset
is a query. Prints each query's top matches and, when both sequences have ground-truth poses in one
world frame (e.g. two drives through the same simulated town), recall@k: the share of queries with a
database frame within --radius metres whose top k contain one.

    python examples/embed_and_query.py runs/demo OTHER_DATASET --top 5
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository, for stages.*


def search(database: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, k) database indices and L2 distances, nearest first."""
    import faiss

    index = faiss.IndexFlatL2(database.shape[1])
    index.add(np.ascontiguousarray(database, dtype=np.float32))
    squared, found = index.search(np.ascontiguousarray(queries, dtype=np.float32), min(k, len(database)))
    return found.astype(np.int64), np.sqrt(np.maximum(squared, 0.0))


def recall_at(found: np.ndarray, query_xyz: np.ndarray, database_xyz: np.ndarray, radius: float,
              ks: list[int]) -> dict:
    from scipy.spatial import cKDTree

    near = cKDTree(database_xyz).query_ball_point(query_xyz, r=radius)
    has_truth = np.array([len(n) > 0 for n in near])
    out: dict = {"queries_with_ground_truth": int(has_truth.sum())}
    for k in ks:
        hit = [bool(set(found[q, :k].tolist()) & set(near[q])) for q in range(len(found)) if has_truth[q]]
        out[f"recall@{k}"] = float(np.mean(hit)) if hit else float("nan")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished run directory (its model/ and export/)")
    parser.add_argument("dataset", type=Path, help="the second sequence (same modality)")
    parser.add_argument("--top", type=int, default=5, help="matches per query")
    parser.add_argument("--radius", type=float, default=None,
                        help="metres for recall (default: the run's evaluate.radius)")
    parser.add_argument("--show", type=int, default=5, help="queries printed with their matches")
    parser.add_argument("--json", type=Path, default=None, help="also write matches and recall as JSON")
    args = parser.parse_args()

    import pyarrow.parquet as pq

    from schemas.errors import PipelineError
    from stages.learning.embedding import embed_dataset
    from stages.io.dataset import open_dataset

    database = np.load(args.run / "export" / "descriptors.npy")
    with tempfile.TemporaryDirectory() as tmp:
        try:
            embed_dataset(args.run / "model", args.dataset, Path(tmp) / "queries.npy")
        except PipelineError as exc:
            raise SystemExit(f"error: {exc}")
        queries = np.load(Path(tmp) / "queries.npy")
    found, distance = search(database, queries, args.top)
    print(f"{len(queries)} queries against {len(database)} database frames, top {found.shape[1]}")
    for q in range(min(args.show, len(queries))):
        pairs = ", ".join(f"{int(i)} ({d:.3f})" for i, d in zip(found[q], distance[q]))
        print(f"  query {q}: {pairs}")

    summary: dict = {"queries": len(queries), "database": len(database), "top": found.tolist(),
                     "distance": distance.round(6).tolist()}
    query_poses = open_dataset(args.dataset).poses
    frames = pq.read_table(args.run / "export" / "frames.parquet", columns=["gt_x", "gt_y", "gt_z"])
    database_xyz = np.column_stack([frames.column(c).to_numpy(zero_copy_only=False) for c in ("gt_x", "gt_y", "gt_z")])
    if query_poses is not None and np.isfinite(database_xyz.astype(float)).all():
        radius = args.radius or json.loads((args.run / "run.json").read_text())["config"]["evaluate"]["radius"]
        ks = sorted({1, min(5, found.shape[1]), found.shape[1]})
        summary.update(recall_at(found, query_poses[:, :3, 3], database_xyz.astype(float), radius, ks),
                       radius=radius)
        print(f"within {radius} m: " + "  ".join(f"recall@{k} {summary[f'recall@{k}']:.2f}" for k in ks)
              + f"  ({summary['queries_with_ground_truth']} queries have a database frame that close)")
    else:
        print("no ground truth for both sequences: recall not computed")
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
