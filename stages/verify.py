"""Verify (contract): geometric check of each candidate pair; accept when it beats eps and the floors."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stages.geometry.paircheck import FrameStore, best_per_frame, pairs_array, run_sharded
from stages.geometry.paircheck2d import (PlanarStore, failure_warning, null_rule, polish_poses, reason_counts,
                                         slide_check, uses_correlative, with_relative_poses)
from stages.geometry.se3 import planar_pose_error

VERSION = 13  # 2: 2D laser scans checked by the correlative matcher against submaps; 3: scored by the margin over the best other pose;
# 4: 2D laser pairs record likelihood and margin; null_score = both tests each against its null threshold;
# 5: panoramas accepted by parallax against their temporal neighbours' (verify.panorama_threshold = parallax),
# earlier epochs' accepted pairs compete for the closest pair of a frame; 6: 3D LiDAR pairs registered against the
# earlier frame's local submap, and those that pass against the later frame's too; 7: ICP's settle step solved from
# its correspondences (one open3d call less per check); 8: 2D laser pairs the propagation predicts accepted by
# their agreement with the predicted pose (verify.prior_check); 9: accepted 2D laser pairs' poses polished at one
# voxel's precision (verify.polish_poses); 10: accepted 2D laser pairs that fit better beyond the search window
# rejected (verify.slide_window); 11: 2D laser pairs between the null's threshold and its far half's accepted when the
# robust pose graph keeps them (verify.graph_check); 12: weak pairs refused because nothing ties their frames say
# so (WEAK_UNTIED, manifest weak_untied); 13: predicted planar steps get a guess's noise in the graph check
SECTIONS = ("verify",)
PAIR_RULES = {"min": np.minimum, "max": np.maximum, "mean": lambda a, b: (a + b) / 2}


def accept_pairs(modality: str, ok: np.ndarray, score: np.ndarray, rmse: np.ndarray, translation: np.ndarray,
                 eps_pair: np.ndarray, *, min_fitness: float, max_rmse: float, max_translation: float,
                 min_inliers: int) -> tuple[np.ndarray, np.ndarray]:
    """(accepted, threshold used). A pair passes when its score is at least the frames' eps and the floor."""
    if modality == "lidar":
        threshold = eps_threshold(eps_pair, min_fitness)
        accepted = ok & (score >= threshold) & (rmse <= max_rmse) & (translation <= max_translation)
    else:
        threshold = eps_threshold(eps_pair, min_inliers)
        accepted = ok & (score >= threshold)
    return accepted, threshold.astype(np.float32)


def eps_threshold(eps_pair: np.ndarray, floor: float) -> np.ndarray:
    """The paper's threshold of each pair: its frames' eps, at least `floor`. A frame whose temporal checks all
    failed has no eps (nan) and accepts nothing."""
    return np.maximum(np.nan_to_num(eps_pair, nan=np.inf), float(floor))


def accept_planar_both(accepted: np.ndarray, likelihood: np.ndarray, likelihood_threshold: float,
                       why: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """verify.null_score = both: a pair that passed on its margin must also reach the likelihood threshold
    of the null. (accepted, reason of a rejection or "")."""
    likely = np.asarray(likelihood, np.float64) >= likelihood_threshold
    why = np.asarray(why, dtype=object).copy()
    why[accepted & ~likely] = f"below likelihood threshold ({likelihood_threshold:.3f})"
    return np.asarray(accepted, bool) & likely, why


def accept_by_prior(ok: np.ndarray, relative: np.ndarray, predicted: np.ndarray, likelihood: np.ndarray,
                    likelihood_threshold: float, max_translation: float, max_rotation_deg: float) -> np.ndarray:
    """(K,) bool: pairs with a predicted relative pose (predicted (K, 4, 4), nan where none) whose matched
    pose lies within max_translation metres and max_rotation_deg degrees of it and whose likelihood reaches
    likelihood_threshold. A false pair must both fit the scans and land where the odometry puts the place."""
    has = np.isfinite(predicted).all(axis=(1, 2))
    metres, degrees = planar_pose_error(relative, np.where(has[:, None, None], predicted, np.eye(4)))
    near = (metres <= max_translation) & (degrees <= max_rotation_deg)
    return np.asarray(ok, bool) & has & near & (np.asarray(likelihood, np.float64) >= likelihood_threshold)


def accept_panorama_pairs(src: np.ndarray, dst: np.ndarray, ok: np.ndarray, score: np.ndarray,
                          eps_pair: np.ndarray, cfg: dict, parallax: np.ndarray | None = None,
                          parallax_reference: np.ndarray | None = None, earlier: tuple | None = None,
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(accepted, threshold, reason of a rejection or "") of panorama pairs.

    A pair that scores like the frames' temporal neighbours (the paper's eps) is the same place. Below
    that, a pair needs verify.panorama_min_inliers, and revisits under another light score well below eps
    while the views 5-10 m along the street from a revisit pass the inlier test too. So, by
    panorama_threshold: parallax = its views move no more than the frames' temporal neighbours
    panorama_parallax_lag frames apart (parallax at most parallax_reference, the geometric mean of its
    frames' references), or up to panorama_parallax_slack times that when it is the closest (least
    parallax) pair of its frames (verify.panorama_pairs); inliers = the best pair (most inliers) of its
    frames; tfvpr = eps alone. earlier = (src, dst, parallax) of the pairs accepted in earlier epochs: they
    compete for "closest" too, or a later epoch, whose candidates leave out every pair already decided,
    would accept the best of what is left, the view 3-4 m along the street (panorama-reverse:400: 17 of 35
    such acceptances wrong in epoch 3)."""
    ok, score = np.asarray(ok, bool), np.asarray(score, np.float64)
    eps = eps_threshold(eps_pair, cfg["min_inliers"]).astype(np.float32)
    like_temporal = ok & (score >= eps)
    rule = cfg["panorama_threshold"]
    if rule == "tfvpr":
        return like_temporal, eps, np.where(ok & ~like_temporal, "below threshold", "").astype(object)
    floor = np.full(len(score), float(max(cfg["panorama_min_inliers"], cfg["min_inliers"])), np.float32)
    passed = ok & (score >= floor)
    why = np.where(ok & ~passed, "below threshold", "").astype(object)
    near = np.zeros(len(score), dtype=bool)
    rank = score
    if rule == "parallax":
        parallax = np.nan_to_num(np.asarray(parallax, np.float64), nan=np.inf)
        limit = np.nan_to_num(np.asarray(parallax_reference, np.float64), nan=-np.inf)
        near = passed & (parallax <= limit)
        why[passed & ~near] = "views further apart than the temporal neighbours' reference"
        passed = passed & (parallax <= float(cfg["panorama_parallax_slack"]) * limit)
        rank = -parallax  # the closest view of the place moves least
    if cfg["panorama_pairs"] == "all":
        accepted = passed | near | like_temporal
    else:
        mutual = cfg["panorama_pairs"] == "mutual"
        k = len(src)
        if rule == "parallax" and earlier is not None and len(earlier[0]):
            src, dst = np.r_[src, earlier[0]], np.r_[dst, earlier[1]]
            rank = np.r_[rank, -np.nan_to_num(np.asarray(earlier[2], np.float64), nan=np.inf)]
            passed_all = np.r_[passed, np.ones(len(earlier[0]), bool)]
        else:
            passed_all = passed
        accepted = (passed & best_per_frame(src, dst, rank, passed_all, mutual)[:k]) | near | like_temporal
        if rule == "inliers":
            why[passed & ~accepted] = f"below eps and not the best pair of {'both frames' if mutual else 'either frame'}"
    why[accepted] = ""
    return accepted, np.where(like_temporal, eps, floor).astype(np.float32), why


def _polish_accepted(store: PlanarStore, table: pa.Table, pairs: np.ndarray, poses: np.ndarray,
                     accepted: np.ndarray, executor) -> tuple[pa.Table, np.ndarray, int]:
    """The accepted 2D pairs' relative poses polished at one voxel's precision (paircheck2d.polish_poses);
    column polish_shift = metres each moved (nan for pairs not accepted). Returns (table, the poses after it,
    pairs moved > 0.1 m)."""
    rows = np.flatnonzero(accepted)
    poses = poses.copy()
    polished = polish_poses(store, pairs[rows], poses[rows], executor)
    shift = np.full(len(poses), np.nan, dtype=np.float32)
    shift[rows] = np.linalg.norm(polished[:, :2, 3] - poses[rows, :2, 3], axis=1)
    poses[rows] = polished
    return (with_relative_poses(table, poses).append_column("polish_shift", pa.array(shift)), poses,
            int((shift[rows] > 0.1).sum()))


SLID = "fits better beyond the search window (a stretch of path or corridor that repeats)"


def _reject_slid(store: PlanarStore, table: pa.Table, pairs: np.ndarray, poses: np.ndarray, accepted: np.ndarray,
                 why: np.ndarray, window: float, margin: float, executor) -> tuple[pa.Table, np.ndarray, int]:
    """Accepted 2D pairs searched again over +- window (paircheck2d.slide_check) and rejected when a pose beyond
    the search window fits better by margin (their why set to SLID, in place); columns slide_gain and
    slide_distance (nan for pairs not accepted). Returns (table, accepted, pairs rejected)."""
    rows = np.flatnonzero(accepted)
    slid_rows, gain, distance = slide_check(store, pairs[rows], poses[rows], window, margin, executor)
    columns = {name: np.full(len(accepted), np.nan, dtype=np.float32) for name in ("slide_gain", "slide_distance")}
    columns["slide_gain"][rows], columns["slide_distance"][rows] = gain, distance
    slid = np.zeros(len(accepted), dtype=bool)
    slid[rows] = slid_rows
    why[slid] = SLID
    for name, values in columns.items():
        table = table.append_column(name, pa.array(values))
    return table, accepted & ~slid, int(slid.sum())


INCONSISTENT = "not consistent with the motion and the other closures"
WEAK_INCONSISTENT = f"below threshold; above the far null's, but {INCONSISTENT}"
WEAK_UNTIED = ("below threshold; above the far null's, but nothing ties its frames (failed temporal links "
               "between them, no closure across: verify.graph_weak_max_gaps)")


def graph_keeps(check: dict, inputs: dict[str, Path], pairs: np.ndarray, poses: np.ndarray, strong: np.ndarray,
                weak: np.ndarray | None = None, graph_check: str = "all", graph_weak: str = "together",
                max_gaps: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(K,) bool, (K,) bool: which of the pairs, strong or weak, the robust pose graph accepts (verify.graph_check
    and graph_weak, posegraph.keep_pairs), the graph of the odometry (consistency.odometry), the closures
    accepted in earlier epochs and these; and the weak pairs refused only because nothing ties their frames. A
    margin that a mirrored corridor reaches cannot tell one corridor from a look-alike; the motion between the
    closures can."""
    from stages.geometry.posegraph import keep_pairs
    from stages.io.odometry import odometry_of, predicted_steps
    from stages.learning.labels import accepted_closures, load_labels

    runs = pq.read_table(inputs["frames"] / "frames.parquet", columns=["run"]).column("run").to_numpy().astype(np.int64)
    odometry, source, gaps = odometry_of(check["odometry"], inputs["frames"], inputs["calibration"], runs,
                                         check["min_fitness"])
    guessed = predicted_steps(source, inputs["calibration"], len(runs))
    earlier = accepted_closures(load_labels(inputs["labels"])[1])
    weak = np.zeros(len(strong), dtype=bool) if weak is None else weak
    return keep_pairs(check, odometry, gaps, runs, earlier, pairs, poses, strong, weak, graph_check, graph_weak,
                      max_gaps, guessed)


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    cfg = conf["verify"]
    store = FrameStore(inputs["frames"])
    candidates = pq.read_table(inputs["candidates"] / "candidates.parquet")
    eps = np.load(inputs["calibration"] / "eps.npy")
    src = candidates.column("src").to_numpy()
    dst = candidates.column("dst").to_numpy()
    planar = uses_correlative(store.meta, cfg)  # 2D laser: submap against submap, threshold from the null
    slide = planar and cfg["slide_window"] > cfg["search_window"]  # verify.slide_window on
    if planar:
        checker = PlanarStore(inputs["frames"], cfg, inputs["calibration"]).using("submap")
    elif store.modality == "lidar" and cfg["threshold_rule"] == "null" and cfg["lidar_submap_radius"] > 0:
        # the null rule's one threshold: pairs reaching it are confirmed the other way (FrameStore.with_submaps)
        confirm = float(max(np.nanmax(eps), cfg["min_fitness"])) if np.isfinite(eps).any() else None
        checker = store.with_submaps(inputs["calibration"], int(cfg["lidar_submap_max_frames"]), confirm)
    else:
        checker = store
    table = run_sharded(checker, pairs_array(src, dst), cfg, out / "shards", env.executor, env.progress,
                        f"verify e{env.epoch}")
    poses = np.array(table.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    translation = np.linalg.norm(poses[:, :3, 3], axis=1) if len(poses) else np.zeros(0)
    ok = table.column("ok").to_numpy(zero_copy_only=False)
    score = table.column("score").to_numpy(zero_copy_only=False)
    eps_pair = PAIR_RULES[cfg["eps_pair"]](eps[src], eps[dst]) if len(src) else np.zeros(0)
    if store.modality == "panorama":
        reference = np.load(inputs["calibration"] / "parallax_reference.npy")
        reference_pair = np.sqrt(reference[src] * reference[dst]) if len(src) else np.zeros(0, np.float32)
        decided = pq.read_table(inputs["labels"] / "decisions.parquet", columns=["src", "dst", "accepted", "parallax"])
        decided = decided.filter(decided.column("accepted"))
        earlier = tuple(decided.column(name).to_numpy(zero_copy_only=False) for name in ("src", "dst", "parallax"))
        # A pair explained by a pure turn (no translation) shows no parallax to read a distance from: its
        # inliers may all lie far off (panorama:100: a look-alike 20 m away, 67 inliers, 0.6 degrees)
        parallax = np.where(translation > 0, table.column("parallax").to_numpy(zero_copy_only=False), np.nan)
        accepted, threshold, why = accept_panorama_pairs(src, dst, ok, score, eps_pair, cfg, parallax, reference_pair,
                                                         earlier)
        table = table.append_column("parallax_reference", pa.array(reference_pair.astype(np.float32)))
    else:
        accepted, threshold = accept_pairs(
            store.modality, ok, score, np.nan_to_num(table.column("rmse").to_numpy(zero_copy_only=False), nan=0.0),
            translation, eps_pair, min_fitness=0.0 if planar else cfg["min_fitness"], max_rmse=cfg["max_rmse"],
            max_translation=cfg["max_translation"], min_inliers=cfg["min_inliers"])
        why = np.where(accepted, "", "below threshold").astype(object)
        if planar and cfg["threshold_rule"] == "null" and null_rule(cfg) == "both":
            limit = json.loads((inputs["calibration"] / "null_thresholds.json").read_text())["likelihood"]
            accepted, why = accept_planar_both(accepted, table.column("likelihood").to_numpy(zero_copy_only=False),
                                               limit, why)
            threshold_likelihood = np.full(len(accepted), limit, dtype=np.float32)
            table = table.append_column("threshold_likelihood", pa.array(threshold_likelihood))
        by_prior = np.zeros(len(accepted), dtype=bool)
        predicts = "predicted_pose" in candidates.column_names
        if planar and cfg["threshold_rule"] == "null" and cfg["prior_check"] and predicts:
            null = np.load(inputs["calibration"] / "null_likelihood.npy")
            null = null[np.isfinite(null)]
            limit = float(np.quantile(null, 1 - cfg["prior_false_accept_rate"])) if len(null) else np.inf
            predicted = np.array([np.full(16, np.nan) if p is None else p
                                  for p in candidates.column("predicted_pose").to_pylist()]).reshape(-1, 4, 4)
            by_prior = ~accepted & accept_by_prior(ok, poses, predicted, table.column("likelihood").to_numpy(
                zero_copy_only=False), limit, cfg["prior_translation"], cfg["prior_rotation_deg"])
            accepted = accepted | by_prior
            why[by_prior] = ""
        table = table.append_column("accepted_by_prior", pa.array(by_prior))
        weak = np.zeros(len(accepted), dtype=bool)
        graph = cfg["graph_check"] if planar and "closure_check" in conf else "off"
        if graph != "off" and cfg["threshold_rule"] == "null" and cfg["null"] == "mirror" and \
                null_rule(cfg) == "margin":  # the far half's threshold is a lower margin threshold of the mirror null
            limit = json.loads((inputs["calibration"] / "null_thresholds.json").read_text())["margin_far"]
            weak = ok.astype(bool) & ~accepted & (score >= limit)
        pairs = np.stack([src, dst], axis=1)
        if planar and cfg["polish_poses"]:
            table, poses, polished = _polish_accepted(checker, table, pairs, poses, accepted | weak, env.executor)
        if slide:
            table, kept, slid = _reject_slid(checker, table, pairs, poses, accepted | weak, why, cfg["slide_window"],
                                             cfg["slide_margin"], env.executor)
            accepted, weak = accepted & kept, weak & kept
        if weak.any() or (graph == "all" and accepted.any()):
            kept, untied = graph_keeps(conf["closure_check"], inputs, pairs, poses, accepted, weak, graph,
                                       cfg["graph_weak"], cfg["graph_weak_max_gaps"])
            refused = accepted & ~kept
            why[refused] = INCONSISTENT
            why[weak & ~kept] = WEAK_INCONSISTENT
            why[weak & untied] = WEAK_UNTIED
            why[weak & kept] = ""
            accepted = kept
            graph_refused, weak_untied = int(refused.sum()), int((weak & untied).sum())
        else:
            graph_refused = weak_untied = 0
        if planar:
            table = table.append_column("weak", pa.array(weak))
    reasons = np.array(table.column("reason").to_pylist(), dtype=object)
    fill = (reasons == "") & (why != "")
    reasons[fill] = why[fill]
    table = table.append_column("accepted", pa.array(accepted)).append_column("threshold", pa.array(threshold))
    table = table.set_column(table.schema.get_field_index("reason"), "reason", pa.array(reasons.tolist(), pa.string()))
    table = table.append_column("feature_distance", candidates.column("feature_distance"))
    if "proposed_by" in candidates.column_names:  # which descriptor space proposed the pair (expand)
        table = table.append_column("proposed_by", candidates.column("proposed_by"))
    pq.write_table(table, out / "verified.parquet")
    counts = reason_counts(table)
    ok = table.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    if store.modality == "panorama":  # a candidate with too few inliers was scored: it is another place
        from stages.geometry.panorama import VERDICTS

        ok = ok | np.isin(np.array(table.column("reason").to_pylist(), dtype=object), VERDICTS)
        counts = {reason: count for reason, count in counts.items() if reason not in VERDICTS}
    touched = np.unique(np.concatenate([src, dst]))
    scored = np.unique(np.concatenate([src[ok], dst[ok]]))
    warning = failure_warning(f"verify e{env.epoch}", len(touched) - len(scored), len(touched), counts)
    if warning:
        env.log.warning(warning)
    return {"pairs": len(src), "accepted": int(accepted.sum()), "matcher": "correlative" if planar else "default",
            **({"poses_polished": polished} if planar and cfg["polish_poses"] else {}),
            **({"rejected_slid": slid} if slide else {}),
            **({"weak_pairs": int(weak.sum()), "weak_confirmed": int((weak & accepted).sum()),
                "graph_refused": graph_refused, "weak_untied": weak_untied} if planar else {}),
            "unscorable": counts, "frames_unverifiable": int(len(touched) - len(scored)),
            "pairs_per_s": None if env.elapsed() == 0 else round(len(src) / env.elapsed(), 1)}
