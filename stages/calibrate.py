"""Calibrate: the verification thresholds, written as eps.npy (one per frame).

verify.threshold_rule = tfvpr: the paper's eps_i from frame i against its temporal neighbours, which are
known to show the same place, so their scores say what "same place" scores like for this frame (open
street vs. cluttered yard). null (the default for LiDAR and 2D laser): one threshold per sequence from an
empirical null, pairs that no rigid motion explains scored by the same check. Panoramas also get each
frame's parallax reference (parallax_reference.npy): how much its views move between temporal neighbours
verify.panorama_parallax_lag frames apart. Computed once per run, not per epoch: it depends on the data and
the check, not on the model."""
from __future__ import annotations

import json
from pathlib import Path
from statistics import NormalDist

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stages.learning.labels import load_labels
from stages.geometry.paircheck import FrameStore, pairs_array, run_sharded
from stages.geometry.submaps import chain_links, lidar_submap_chunk
from stages.geometry.paircheck2d import (NULL_NEAR_WINDOW, NULL_SEED, calibrate_planar, failure_warning, null_pairs,
                                         reason_counts, uses_correlative)

VERSION = 16  # 2: failed temporal checks no longer lower eps_i; 3: 2D laser submaps + mirror null; 4: null scored by the margin;
# 5: the null records likelihood and margin, both thresholds (null_thresholds.json); 6: 3D LiDAR threshold from a mirror null;
# 7: panoramas' parallax reference; 8: 3D LiDAR local submaps, the null scored against them;
# 9: 3D LiDAR under the null rule registers frames up to verify.lidar_registration_window apart; ICP's settle step
# solved from its correspondences; 10: 2D laser links that are ambiguous or too long fail, failed ones are tried
# again scan against submap, and those that hold are refined with a prior toward the typical step; 11: a link
# the prior would make fit worse keeps its pose; the 2D null's size is verify.planar_null_pairs; 12: ... and so does
# one the prior would make longer than the step limit; 13: the 2D null's far half has its own margin threshold
# (verify.graph_check); 14: failed links are predicted after the step prior (verify.link_predict_min_fit);
# 15: held links refined against the submap of the frames before them (verify.link_submap_refine);
# 16: failed links may be bridged at constant velocity (verify.link_bridge)
SECTIONS = ("verify", "ingest")  # ingest: the voxel and normal settings 3D LiDAR submaps are prepared with

SUBMAP_CHUNK_FRAMES = 250  # frames per submap task: 8 tasks for 2,000 frames, each carrying ~2 MB of clouds
RULES = {"min": np.min, "mean": np.mean, "median": np.median, "max": np.max}


def per_frame_thresholds(n: int, src: np.ndarray, dst: np.ndarray, scores: np.ndarray, rule: str,
                         ok: np.ndarray | None = None) -> np.ndarray:
    """eps_i = rule over the scores of the checked pairs touching i (nan when i has none).

    Checks with ok False are left out: a failed check (too few points, no convergence) says nothing about
    what "same place" scores like, and counting it as 0 dragged eps_i down until aliased pairs passed on
    sparse 2D laser scans."""
    if ok is not None:
        ok = np.asarray(ok, dtype=bool)
        src, dst, scores = np.asarray(src)[ok], np.asarray(dst)[ok], np.asarray(scores)[ok]
    reduce = RULES[rule]
    rows = np.concatenate([src, dst])
    vals = np.concatenate([scores, scores]).astype(np.float64)
    order = np.argsort(rows, kind="stable")
    rows, vals = rows[order], vals[order]
    eps = np.full(n, np.nan, dtype=np.float32)
    if len(rows) == 0:
        return eps
    starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    for start, stop in zip(starts, np.r_[starts[1:], len(rows)]):
        eps[rows[start]] = reduce(vals[start:stop])
    return eps


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    cfg = conf["verify"]
    store = FrameStore(inputs["frames"])
    if uses_correlative(store.meta, cfg):
        return _main_planar(cfg, inputs, out, env)
    sets, _ = load_labels(inputs["labels"])
    indptr, indices = sets["temporal"]
    rows = np.repeat(np.arange(len(indptr) - 1, dtype=np.int64), np.diff(indptr))
    upper = rows < indices  # each undirected temporal pair once
    if store.modality == "lidar" and cfg["threshold_rule"] == "null":  # no eps_i: the chain and odometry suffice
        upper &= indices - rows <= int(cfg["lidar_registration_window"])
    pairs = pairs_array(rows[upper], indices[upper])
    table = run_sharded(store, pairs, cfg, out / "shards", env.executor, env.progress, "temporal pairs")
    n = len(indptr) - 1
    ok = table.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    eps = per_frame_thresholds(n, table.column("src").to_numpy(), table.column("dst").to_numpy(),
                               table.column("score").to_numpy(zero_copy_only=False), cfg["eps_rule"], ok=ok)
    pq.write_table(table, out / "temporal_checks.parquet")
    counts = reason_counts(table)
    warning = failure_warning("calibrate", int(np.isnan(eps).sum()), n, counts)
    if warning:
        env.log.warning(warning)
    summary = {"temporal_pairs": len(pairs), "ok_share": float(ok.mean()) if len(ok) else 0.0,
               "eps_median": float(np.nanmedian(eps)) if np.isfinite(eps).any() else None,
               "frames_uncalibrated": int(np.isnan(eps).sum()), "failures": counts, "threshold_rule": "tfvpr"}
    if store.modality == "panorama":
        reference = parallax_reference(n, table.column("src").to_numpy(), table.column("dst").to_numpy(),
                                       table.column("parallax").to_numpy(zero_copy_only=False), ok,
                                       int(cfg["panorama_parallax_lag"]))
        np.save(out / "parallax_reference.npy", reference)
        summary["parallax_reference_median_deg"] = (round(float(np.degrees(np.median(reference))), 3)
                                                    if np.isfinite(reference).any() else None)
    if store.modality == "lidar" and cfg["threshold_rule"] == "null":
        if cfg["lidar_submap_radius"] > 0:
            summary.update(write_lidar_submaps(store, table, cfg, conf["ingest"], out, env.executor))
            store = store.with_submaps(out, int(cfg["lidar_submap_max_frames"]))
        threshold, null_summary = lidar_null_threshold(store, inputs["frames"], cfg, out, env)
        np.save(out / "eps_tfvpr.npy", eps)  # the paper's eps_i (from the nearest neighbours), for comparison
        eps = np.full(n, threshold, dtype=np.float32)
        summary.update(threshold_rule="null", **null_summary)
    np.save(out / "eps.npy", eps)
    return summary


def write_lidar_submaps(store: FrameStore, temporal: pa.Table, cfg: dict, ingest_cfg: dict, out: Path,
                        executor=None) -> dict:
    """Every 3D LiDAR frame's local submap (submaps.build_lidar_submap) into out/submap_xyz.f32,
    submap_normals.f32 and submap_offsets.npy, chained along the consecutive temporal registrations that
    reach verify.min_fitness (a weaker one ends the chain there). Built in chunks of frames on the executor
    (normal estimation is most of the cost: 17 s for reverse:2000 in one process)."""
    n = len(store.offsets) - 1
    src = temporal.column("src").to_numpy()
    consecutive = temporal.column("dst").to_numpy() == src + 1
    poses = np.array(temporal.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    ok = temporal.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    strong = ok & (temporal.column("score").to_numpy(zero_copy_only=False) >= float(cfg["min_fitness"]))
    links, link_ok = chain_links(n, src[consecutive], poses[consecutive], strong[consecutive])
    reach = int(cfg["lidar_submap_max_frames"])
    settings = {"radius": float(cfg["lidar_submap_radius"]), "max_frames": reach,
                "voxel": float(ingest_cfg["verify_voxel"]), "normal_radius": float(ingest_cfg["normal_radius"]),
                "normal_max_nn": int(ingest_cfg["normal_max_nn"])}
    tasks = [{"first": lo, "last": min(lo + SUBMAP_CHUNK_FRAMES, n), "links": links, "link_ok": link_ok,
              "settings": settings,
              "clouds": {j: store.frame(j)[0]
                         for j in range(max(0, lo - reach), min(lo + SUBMAP_CHUNK_FRAMES + reach, n))}}
             for lo in range(0, n, SUBMAP_CHUNK_FRAMES)]
    results = executor.map(lidar_submap_chunk, tasks) if executor is not None else map(lidar_submap_chunk, tasks)
    offsets, sizes = [np.zeros(1, np.int64)], []
    with open(out / "submap_xyz.f32", "wb") as points, open(out / "submap_normals.f32", "wb") as normals:
        for xyz, nrm, counts, members in results:  # in frame order
            points.write(xyz.astype(np.float32).tobytes())
            normals.write(nrm.astype(np.float32).tobytes())
            offsets.append(offsets[-1][-1] + np.cumsum(counts))
            sizes.append(members)
    offsets, sizes = np.concatenate(offsets), np.concatenate(sizes) if sizes else np.zeros(0)
    np.save(out / "submap_offsets.npy", offsets.astype(np.int64))
    return {"submap_frames_median": float(np.median(sizes)) if len(sizes) else 0.0,
            "submap_points_median": float(np.median(np.diff(offsets))) if n else 0.0,
            "links_ok_share": float(link_ok.mean()) if len(link_ok) else 0.0}


def parallax_reference(n: int, src: np.ndarray, dst: np.ndarray, parallax: np.ndarray, ok: np.ndarray,
                       lag: int) -> np.ndarray:
    """(n,) radians: the median parallax of frame i against its temporal neighbours `lag` frames away.

    Two panoramas fix no distance, but the sequence has its own unit: a revisit whose views move less than
    the frame's neighbours `lag` frames apart is at most about that far away, whatever the depth of the
    street. A frame with no such check that passed (the end of a run, failed checks) gets the sequence's
    median."""
    src, dst = np.asarray(src, np.int64), np.asarray(dst, np.int64)
    at_lag = np.abs(dst - src) == lag
    reference = per_frame_thresholds(n, src[at_lag], dst[at_lag], np.nan_to_num(parallax[at_lag], nan=0.0),
                                     "median", ok=np.asarray(ok, bool)[at_lag] & np.isfinite(parallax[at_lag]))
    known = np.isfinite(reference)
    return np.where(known, reference, np.median(reference[known]) if known.any() else np.nan).astype(np.float32)


def lidar_null_threshold(store: FrameStore, frames_dir: Path, cfg: dict, out: Path, env) -> tuple[float, dict]:
    """The ICP fitness a LiDAR pair must reach: the (1 - false_accept_rate) quantile of an empirical null.

    Temporal neighbours score like the same place seen from the same lane, so the paper's eps_i turned
    away most revisits from the other lane or heading (reverse:700: 27 % of the true candidates passed).
    The null scores pairs that no rigid motion explains, with the same check: verify.null = mirror pairs
    frames (half temporal neighbours, half far apart) with the mirror image of the second, mirror-far only
    the far ones; far pairs frames far apart in time as they are (the sequence's true revisits raise it)."""
    runs = pq.read_table(frames_dir / "frames.parquet", columns=["run"]).column("run").to_numpy()
    kind = cfg["null"]
    pairs = null_pairs(runs, NULL_NEAR_WINDOW, int(cfg["null_pairs"]), NULL_SEED, kind)
    checker = store.mirrored() if kind.startswith("mirror") else store
    null = run_sharded(checker, pairs, cfg, out / "shards_null", env.executor, env.progress, f"null pairs ({kind})")
    ok = null.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    scores = np.where(ok, null.column("score").to_numpy(zero_copy_only=False), 0.0).astype(np.float32)
    np.save(out / "null_scores.npy", scores)
    rate = float(cfg["false_accept_rate"])
    centre, spread = normal_fit(scores[ok])
    threshold = max(centre + spread * float(NormalDist().inv_cdf(1.0 - rate)), float(cfg["min_fitness"]))
    (out / "null_thresholds.json").write_text(json.dumps({"score": threshold}))
    quantiles = {q: round(float(np.quantile(scores, q)), 4) for q in (0.5, 0.9, 0.99, 1.0 - rate)} if len(scores) else {}
    return threshold, {"null": kind, "null_pairs": int(len(scores)), "null_threshold": round(threshold, 4),
                       "null_quantiles": quantiles, "null_normal_fit": [round(centre, 4), round(spread, 4)]}


def normal_fit(scores: np.ndarray) -> tuple[float, float]:
    """(centre, spread) of a normal through the null's median and its 97.5th percentile (Efron's empirical
    null, fitted to the upper half, where false accepts come from). At a rate of 0.002 the empirical
    quantile rests on the 2-3 highest of 1,000 null pairs (lidar:300: 99.8th percentile 0.781, 99.9th
    0.801, maximum 0.816); the 97.5th on 25. The LiDAR null is skewed to the right on long sequences
    (reverse:2000: spread 0.076 from the 2.5th percentile, 0.095 from the 97.5th), so a symmetric fit
    set the threshold too low there. inf when no null pair was scored (nothing is accepted)."""
    if len(scores) < 2:
        return float("inf"), 0.0
    mid, high = np.quantile(np.asarray(scores, np.float64), [0.5, 0.975])
    return float(mid), float(high - mid) / float(NormalDist().inv_cdf(0.975))


def _main_planar(cfg: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    """2D laser scans: consecutive-scan links, local submaps, thresholds from the mirror null (paircheck2d).

    eps.npy holds the threshold of the score column; null_thresholds.json those of the likelihood and the
    margin (verify.null_score = both tests both)."""
    res = calibrate_planar(inputs["frames"], cfg, out, env.executor, env.progress)
    links = res["links"]
    if cfg["threshold_rule"] == "null":
        eps = np.full(res["frames"], res["threshold"], dtype=np.float32)
    else:  # tfvpr: eps_i from the frame's registrations to its temporal neighbours (here: consecutive scans)
        eps = per_frame_thresholds(res["frames"], links.column("src").to_numpy(), links.column("dst").to_numpy(),
                                   links.column("score").to_numpy(zero_copy_only=False), cfg["eps_rule"],
                                   ok=links.column("ok").to_numpy(zero_copy_only=False))
    np.save(out / "eps.npy", eps)
    warning = failure_warning("calibrate", res["failed_frames"], res["frames"], res["summary"]["link_failures"])
    if warning:
        env.log.warning(warning)
    return {"matcher": "correlative", "threshold_rule": cfg["threshold_rule"], **res["summary"],
            "eps_median": float(np.nanmedian(eps)) if np.isfinite(eps).any() else None}
