"""Expand: candidate pairs for verification from one or two descriptor spaces, and around known closures.

learned: the epoch's embedding (made by train, or describe for a baseline), faiss top-k, candidates under
tau_i (the TF-VPR rule). training_free (default on for the learned variants): also the top-k neighbours of
the modality's training-free descriptor (the describe entry: Scan Context ring key + column-shift re-rank,
or ORB-VLAD), which no epoch changes. propagated (from the second epoch on, LiDAR and 2D laser): the frames
around each closure accepted so far, paired with the other visit by the odometry (stages.retrieval.propagate):
a revisit is a stretch, and its ends and gaps are what the descriptors missed. Deduplicated; `proposed_by`
says which source proposed each pair ("propagated" only where no descriptor did); `predicted_pose` holds the
relative pose the propagation predicts for a pair (null where it predicts none), for verify's prior check."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stages.learning.labels import accepted_closures, csr_contains, load_labels
from stages.retrieval.neighbours import (DescriptorSpace, feature_candidates, pair_distances, top_k_pairs,
                                        union_pairs)
from stages.retrieval.propagate import joined, propagated_pairs

VERSION = 8  # 2: a second, training-free source of candidates; proposed_by; 3: expand.learned_distance;
# 4: the propagated source; 5: predicted_pose, no prediction across an odometry gap, no ground truth as odometry,
# seeds checked by the robust pose graph (expand.propagation_seeds); 6: no seed touches a frame the odometry
# does not tie to a neighbour; 7: the seed check's planar gaps get a loose step prior; 8: and predicted steps
# a guess's (posegraph.PREDICTED_STEP_SIGMA_T)
SECTIONS = ("expand",)

CANDIDATES_SCHEMA = pa.schema([("src", pa.int64()), ("dst", pa.int64()), ("feature_distance", pa.float32()),
                               ("proposed_by", pa.string()), ("predicted_pose", pa.list_(pa.float64(), 16))])


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    cfg = conf["expand"]
    from stages.describe import load_descriptors

    # a training-free variant's own descriptor is the training-free space (plan: space = "training_free")
    space = conf.get("space", "learned")
    descriptors = load_descriptors(inputs["model"])
    sets, decisions = load_labels(inputs["labels"])
    n = len(descriptors)
    decided = (decisions.column("src").to_numpy() * n + decisions.column("dst").to_numpy()).astype(np.int64)
    learned = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    tau = np.full(n, np.nan, dtype=np.float32)
    if "learned" in cfg["sources"] or space == "training_free":
        spaces = [descriptors]
        if isinstance(descriptors, DescriptorSpace) and descriptors.rerank is not None and space == "learned":
            spaces = {"reranked": [descriptors], "l2": [descriptors.vectors],
                      "both": [descriptors, descriptors.vectors]}[cfg["learned_distance"]]
        found = [feature_candidates(searched, sets["temporal"], sets["nonneg"], top_k=cfg["top_k"],
                                    tau_rule=cfg["tau_rule"], max_per_frame=cfg["max_candidates_per_frame"],
                                    exclude_codes=decided, exact_max_frames=cfg["exact_max_frames"],
                                    chunk=cfg["chunk_frames"], progress=env.progress) for searched in spaces]
        for candidates in found:
            learned = union_pairs(n, learned, (candidates["src"], candidates["dst"]))[:2]
        tau = found[0]["tau"]  # tau.npy: in the first distance searched (the re-ranked one unless l2 alone)
    free = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if "free" in inputs and "training_free" in cfg["sources"]:
        free = top_k_pairs(load_descriptors(inputs["free"]), sets["nonneg"], cfg["training_free_k"],
                           exclude_codes=decided, exact_max_frames=cfg["exact_max_frames"], chunk=cfg["chunk_frames"])
    src, dst, proposed = union_pairs(n, learned, free, names=(space, "training_free"))
    predicted = [None] * len(src)
    seeds = {}
    if "odometry" in conf:  # plan: the propagated source, from the second epoch on
        src, dst, proposed, predicted, seeds = add_propagated(cfg, conf["odometry"], conf.get("seed_check"), inputs,
                                                              sets, decisions, decided, (src, dst, proposed))
    distance = pair_distances(descriptors, src, dst) if len(src) else np.zeros(0, np.float32)
    table = pa.table({"src": src, "dst": dst, "feature_distance": distance.astype(np.float32),
                      "proposed_by": pa.array(proposed.tolist(), pa.string()),
                      "predicted_pose": pa.array(predicted, pa.list_(pa.float64(), 16))}, schema=CANDIDATES_SCHEMA)
    pq.write_table(table, out / "candidates.parquet")
    np.save(out / "tau.npy", tau)
    counts = {name: int((proposed == name).sum()) for name in ("learned", "training_free", "both", "propagated")}
    return {"candidates": table.num_rows, "proposed_by": counts, "brute_force_pairs": n * (n - 1) // 2, **seeds}


def add_propagated(cfg: dict, odometry_cfg: dict, seed_check: dict | None, inputs: dict[str, Path], sets: dict,
                   decisions: pa.Table, decided: np.ndarray, pairs: tuple
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list, dict]:
    """The pairs the closures accepted so far predict around them (stages.retrieval.propagate), less the
    decided ones, the non-negatives and the stretches already joined; those no descriptor proposed are
    labelled "propagated". seed_check (consistency settings): only the closures the robust pose graph keeps
    seed it. Returns the merged (src, dst, proposed_by, predicted pose: 16 numbers or None) and seed counts."""
    from stages.geometry.posegraph import check_with, odometry_segments
    from stages.io.odometry import odometry_of, planar_scans, predicted_steps

    src, dst, proposed = pairs
    n = len(sets["pos"][0]) - 1
    seed_src, seed_dst, relative = accepted_closures(decisions)
    closures = len(seed_src)
    if closures == 0:
        return src, dst, proposed, [None] * len(src), {}
    runs = pq.read_table(inputs["frames"] / "frames.parquet", columns=["run"]).column("run").to_numpy().astype(np.int64)
    odometry, source, gaps = odometry_of(odometry_cfg["choice"], inputs["frames"], inputs["calibration"], runs,
                                         odometry_cfg["min_fitness"])
    # a frame without a registration breaks the chain: nothing is predicted across it
    segments = odometry_segments(runs, gaps)
    if seed_check is not None:  # a wrong closure would propose its look-alike neighbours as a consistent streak
        kept = check_with(seed_check, odometry, gaps, runs, seed_src, seed_dst, relative,
                          dof=3 if planar_scans(inputs["frames"]) else 6,
                          guessed=predicted_steps(source, inputs["calibration"], len(runs)))
        seed_src, seed_dst, relative = seed_src[kept], seed_dst[kept], relative[kept]
    seeds = {"propagation_seeds": int(len(seed_src)), "closures_not_seeding": int(closures - len(seed_src))}
    a, b, _, pose = propagated_pairs(odometry, segments, seed_src, seed_dst, relative, cfg["propagation_window"],
                                     cfg["propagation_radius"])
    keep = ~np.isin(a * n + b, decided) & ~csr_contains(sets["nonneg"], a, b)
    keep &= ~joined(sets["pos"], a, b, cfg["propagation_window"])
    a, b, pose = a[keep], b[keep], pose[keep]
    code = src * n + dst
    new = ~np.isin(a * n + b, code)
    merged = np.concatenate([code, a[new] * n + b[new]])
    order = np.argsort(merged, kind="stable")
    labels = np.concatenate([proposed, np.full(int(new.sum()), "propagated", dtype=object)])
    predicted = np.full(len(merged), None, dtype=object)
    predicted[np.searchsorted(merged[order], a * n + b)] = list(pose.reshape(-1, 16))
    return merged[order] // n, merged[order] % n, labels[order], predicted.tolist(), seeds
