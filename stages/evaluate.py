"""Evaluate (only when ground-truth poses exist; they never feed training except in `supervised`):
Recall@1/5/10, heading diversity, edge precision and revisit coverage per epoch and final, and their
figures; the report stage puts them into report.html."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

VERSION = 3  # 2: precision of the closures the consistency stage kept, ATE of its trajectories; 3: figures only
# (the report stage writes the page), whole-number epoch ticks
SECTIONS = ("evaluate",)
KS = (1, 5, 10)


def retrieval_metrics(descriptors, gt: tuple, yaws: np.ndarray, runs: np.ndarray,
                      exclude_window: int) -> dict:
    from stages.evaluation.metrics import heading_diversity, recall_at_k, retrieve

    gt_sizes = np.diff(gt[0])
    k = int(min(max(max(KS), gt_sizes.max(initial=0)), 200, len(descriptors) - 1))
    retrieved, _ = retrieve(descriptors, k, exclude_window, runs)
    recall = recall_at_k(retrieved, *gt, ks=KS)
    hd = heading_diversity(retrieved, *gt, yaws)
    return {"recall": recall, "hd": hd, "retrieved": retrieved}


def _scalars(d: dict) -> dict:
    return {k: (float(v) if isinstance(v, (float, np.floating)) else int(v) if isinstance(v, (int, np.integer))
                else v) for k, v in d.items() if not isinstance(v, np.ndarray)}


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    from stages.evaluation import report
    from stages.describe import load_descriptors
    from stages.evaluation.metrics import edge_precision, ground_truth_neighbours, revisit_coverage

    cfg = conf["evaluate"]
    frames_dir = inputs["frames"]
    poses = np.load(frames_dir / "poses.npy")
    positions, yaws = poses[:, :3, 3], np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    runs = pq.read_table(frames_dir / "frames.parquet", columns=["run"]).column("run").to_numpy()
    gt = ground_truth_neighbours(positions, cfg["radius"], cfg["exclude_window"], runs)

    epochs = sorted(int(role[5:]) for role in inputs if role.startswith("epoch"))
    per_epoch: dict[str, list[float]] = {"recall@1": [], "recall@5": [], "recall@10": [], "hd_mean": []}
    epoch_rows = []
    final = None
    for e in epochs:
        desc = load_descriptors(inputs[f"epoch{e}"])
        final = retrieval_metrics(desc, gt, yaws, runs, cfg["exclude_window"])
        row = {"epoch": e, **{f"recall@{k}": final["recall"][f"recall@{k}"] for k in KS},
               "hd_mean": final["hd"]["hd_mean"], "hd_mean_diverse_gt": final["hd"]["hd_mean_diverse_gt"]}
        epoch_rows.append(_scalars(row))
        for key in per_epoch:
            per_epoch[key].append(float(row[key]))

    edges = pq.read_table(inputs["export"] / "export" / "edges.parquet")
    edge_stats = {}
    correct_by_kind = {}
    for kind in ("verified", "retrieved"):
        sub = edges.filter(pc.equal(edges.column("kind"), kind))
        pairs = np.stack([sub.column("src").to_numpy(), sub.column("dst").to_numpy()], axis=1).reshape(-1, 2)
        edge_stats[kind] = _scalars(edge_precision(pairs, positions, cfg["radius"]))
        dist = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1) if len(pairs) else np.zeros(0)
        correct_by_kind[kind] = (pairs, dist <= cfg["radius"])
    kept = edges.filter(pc.fill_null(pc.equal(edges.column("consistent"), True), False))
    if kept.num_rows or edges.filter(pc.equal(edges.column("consistent"), False)).num_rows:
        pairs = np.stack([kept.column("src").to_numpy(), kept.column("dst").to_numpy()], axis=1).reshape(-1, 2)
        edge_stats["verified, consistent"] = _scalars(edge_precision(pairs, positions, cfg["radius"]))
    trajectory = _trajectory_errors(inputs["export"] / "export", poses)
    non_temporal = edges.filter(pc.not_equal(edges.column("kind"), "temporal"))
    nt_pairs = np.stack([non_temporal.column("src").to_numpy(), non_temporal.column("dst").to_numpy()],
                        axis=1).reshape(-1, 2)
    ver_pairs = correct_by_kind["verified"][0]
    coverage = {"verified": _scalars(revisit_coverage(ver_pairs, *gt)),
                "verified_or_retrieved": _scalars(revisit_coverage(nt_pairs, *gt))}

    metrics = {"final": {**{f"recall@{k}": final["recall"][f"recall@{k}"] for k in KS},
                         "hd_mean": final["hd"]["hd_mean"], "hd_mean_diverse_gt": final["hd"]["hd_mean_diverse_gt"],
                         "n_queries": final["recall"]["n_queries"],
                         "n_without_ground_truth": final["recall"]["n_without_ground_truth"],
                         "n_diverse_gt": final["hd"]["n_diverse_gt"]},
               "per_epoch": epoch_rows, "edges": edge_stats, "revisit_coverage": coverage,
               "trajectory": trajectory,
               "settings": {"radius": cfg["radius"], "exclude_window": cfg["exclude_window"],
                            "variant": env.variant, "frames": len(positions)}}
    metrics["final"] = _scalars(metrics["final"])
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))

    images = []
    images.append(out / "metrics_vs_epoch.png")
    report.plot_metric_curves(images[-1], {f"{env.variant} {k}": v for k, v in per_epoch.items()},
                              "metrics vs epoch", epochs=epochs)
    images.append(out / "trajectory_recall10.png")
    report.plot_trajectory_values(images[-1], positions, final["recall"]["per_frame_recall@10"],
                                  "per-frame Recall@10")
    images.append(out / "trajectory_hd.png")
    report.plot_trajectory_values(images[-1], positions, final["hd"]["per_frame_hd"], "per-frame heading diversity")
    pairs, correct = correct_by_kind["verified"]
    images.append(out / "verified_edges.png")
    report.plot_edges(images[-1], positions, pairs, correct, "verified edges (green correct, red wrong)")
    # a sequence without revisits has no example to draw (and then no figure to embed)
    if cfg["report_examples"] > 0 and _query_examples(out / "query_examples.png", env, final["retrieved"], gt,
                                                      cfg["report_examples"]):
        images.append(out / "query_examples.png")
    return metrics["final"]


def _trajectory_errors(export_dir: Path, poses: np.ndarray) -> dict:
    """ATE (rigid alignment, no scale) of export's odometry and optimised trajectories, when written."""
    from stages.geometry.posegraph import ate_rigid
    from stages.io.textfiles import read_pose_file

    out = {}
    for name in ("odometry", "optimized"):
        path = export_dir / f"poses_{name}.txt"
        if path.is_file():
            out[f"ate_{name}_m"] = round(ate_rigid(read_pose_file(path), poses), 4)
    return out


def _query_examples(path: Path, env, retrieved: np.ndarray, gt: tuple, count: int) -> bool:
    """A few revisit queries (frames with ground-truth neighbours) with their top-3 retrievals; False when
    the sequence has no such query (nothing written)."""
    from stages.evaluation import report
    from stages.io.dataset import load_frame

    indptr, indices = gt
    queries = np.flatnonzero(np.diff(indptr) > 0)
    if len(queries) == 0:
        return False
    chosen = queries[np.linspace(0, len(queries) - 1, min(count, len(queries))).astype(int)]

    def view(i):
        frame = load_frame(env.dataset, int(i))
        return frame if frame.ndim == 3 else frame[:: max(1, len(frame) // 20000)]

    query_views, retrieved_views, correct = [], [], []
    for q in chosen:
        top = [int(j) for j in retrieved[q][:3] if j >= 0]
        truth = set(indices[indptr[q]:indptr[q + 1]].tolist())
        query_views.append(view(q))
        retrieved_views.append([view(j) for j in top])
        correct.append([j in truth for j in top])
    report.plot_query_examples(path, query_views, retrieved_views, correct)
    return True
