"""Verification of real 2D laser revisit pairs (CARMEN logs): how well does a pair check tell true from false?

For each log in ../shared/data/carmen/ (read in place): seeded pair sets from the corrected poses.
  true  = at most 1 m apart and more than 50 frames apart,
  false = at least 5 m apart,
both drawn evenly over heading-difference bins of 0-180 degrees (issue 14), and
  hard false = at least 5 m and more than 50 frames apart, among the 2 % of such pairs nearest in Scan Context
           ring-key distance: the look-alike places retrieval proposes (a full run's candidates are mostly
           these; random false pairs are far easier).
Each pair is scored by a check;
per log: ROC AUC of the score, share of true / false pairs accepted at the check's default threshold, share
of accepted true pairs whose relative pose is within 0.3 m and 3 degrees of the ground truth, share
unscorable (the check could not score the pair), pairs/s of the pair checks (per-frame preparation, which
the pipeline does once per frame at ingest / calibrate, is timed apart as prep_s). The corrected poses are
a SLAM system's output and glitch in places (csail: one frame's heading 11-20 degrees off, the scans
fitting the matched poses far better); doubtful_ground_truth finds such frames from the scans alone, and
the *_trusted pose figures leave out the pairs that touch them. The correlative check also measures, per
pair, the view the two submaps share at the corrected pose (shared_view): a true pair that shares less than
a false pair fits at its found pose can only be matched somewhere wrong, which bounds the ROC AUC any check
can reach on the log (view_figures).

Checks:
  icp       today's check as verify runs it: ingest's verification cloud (verify_voxel 0.75 m, normals),
            Scan Context yaw seeds, stages icp register_prepared, and verify's accept rule with eps_i = mean
            fitness of the frame against its temporal neighbours (calibrate), eps_pair = max.
  icp_fine  the same with the voxel, normal radius, min points and correspondence distance derived from
            the data (stages.geometry.sensor_settings).
  correlative  the global correlative scan matcher against the candidate's local submap
            (stages.geometry.correlative / submaps), thresholds from an empirical null.

  .venv/bin/python bench/bench_pairs_carmen.py [--checks icp,correlative] [--logs fhw,aces] [--workers 2]
Writes bench/results/pairs_carmen.json (rows of other checks already there are kept).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from multiprocessing import get_context
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data" / "carmen"
LOGS = ("fhw", "aces", "csail", "freiburg-campus")
OUT = ROOT / "bench" / "results" / "pairs_carmen.json"
TRUE_MAX_M, FALSE_MIN_M, MIN_GAP_FRAMES = 1.0, 5.0, 50
HEADING_BINS = 6  # 0-30, ..., 150-180 degrees
PAIRS_PER_SET = 400
POSE_OK_M, POSE_OK_DEG = 0.3, 3.0
SEED = 14


def parse_log(path: Path):
    try:
        from stages.io.carmen import _parse_carmen_log
    except ImportError:  # before the reorganisation (issue 12)
        from stages.readers import _parse_carmen_log
    scans = _parse_carmen_log(path)
    return [s[0] for s in scans], np.stack([s[1] for s in scans])


def _yaw(poses: np.ndarray) -> np.ndarray:
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def heading_difference(yaw: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Degrees (0-180) between the headings of frames a and b."""
    return np.degrees(np.abs(np.arctan2(np.sin(yaw[b] - yaw[a]), np.cos(yaw[b] - yaw[a]))))


def heading_bin(heading_deg: np.ndarray) -> np.ndarray:
    """The HEADING_BINS bin (0-30, ..., 150-180 degrees) of each heading difference."""
    return np.minimum((heading_deg / (180.0 / HEADING_BINS)).astype(int), HEADING_BINS - 1)


def _stratified(pool: np.ndarray, heading_deg: np.ndarray, count: int, rng) -> np.ndarray:
    """Up to `count` rows of pool, as evenly over the heading bins as the pool allows."""
    bins = heading_bin(heading_deg)
    members = [rng.permutation(np.flatnonzero(bins == b)) for b in range(HEADING_BINS)]
    chosen, quota = [], count
    while quota > 0 and any(len(m) for m in members):
        open_bins = [b for b in range(HEADING_BINS) if len(members[b])]
        share = max(1, quota // len(open_bins))
        for b in open_bins:
            take, members[b] = members[b][:share], members[b][share:]
            chosen.extend(take.tolist())
            quota -= len(take)
            if quota <= 0:
                break
    return pool[np.sort(np.asarray(chosen[:count], dtype=np.int64))]


def make_pairs(poses: np.ndarray, seed: int = SEED, count: int = PAIRS_PER_SET) -> tuple[np.ndarray, np.ndarray]:
    """(pairs (P, 2) with a < b, label (P,) bool true revisit) from ground-truth poses, seeded."""
    rng = np.random.default_rng(seed)
    xy, yaw = poses[:, :2, 3], _yaw(poses)
    n = len(poses)
    a, b = np.triu_indices(n, k=1)
    dist = np.linalg.norm(xy[a] - xy[b], axis=1)
    heading = heading_difference(yaw, a, b)
    pool_t = np.flatnonzero((dist <= TRUE_MAX_M) & (b - a > MIN_GAP_FRAMES))
    pool_f = np.flatnonzero(dist >= FALSE_MIN_M)
    t = _stratified(pool_t, heading[pool_t], count, rng)
    f = _stratified(pool_f, heading[pool_f], count, rng)
    pairs = np.concatenate([np.stack([a[t], b[t]], 1), np.stack([a[f], b[f]], 1)])
    return pairs, np.r_[np.ones(len(t), bool), np.zeros(len(f), bool)]


HARD_SHARE = 0.02  # hard false pairs: from this share of the far pairs nearest in ring-key distance


def make_hard_false(points, poses: np.ndarray, seed: int = SEED, count: int = PAIRS_PER_SET) -> np.ndarray:
    """(P, 2) false pairs (>= FALSE_MIN_M apart, > MIN_GAP_FRAMES apart) that look alike to Scan Context's
    rotation-invariant ring key, seeded."""
    from schemas.config import IngestConfig
    from stages.geometry.scancontext import ring_key, scan_context

    ing = IngestConfig()
    keys = np.stack([ring_key(scan_context(np.asarray(p), ing.sc_rings, ing.sc_sectors, ing.max_range))
                     for p in points]).astype(np.float64)
    xy = poses[:, :2, 3]
    a, b = np.triu_indices(len(poses), k=MIN_GAP_FRAMES + 1)
    far = np.linalg.norm(xy[a] - xy[b], axis=1) >= FALSE_MIN_M
    a, b = a[far], b[far]
    dist = np.concatenate([np.linalg.norm(keys[a[k:k + 500_000]] - keys[b[k:k + 500_000]], axis=1)
                           for k in range(0, len(a), 500_000)])
    near = np.argsort(dist, kind="stable")[:max(count, int(HARD_SHARE * len(dist)))]
    pick = np.sort(np.random.default_rng(seed + 2).choice(near, min(count, len(near)), replace=False))
    return np.stack([a[pick], b[pick]], 1)


def roc_auc(score: np.ndarray, label: np.ndarray) -> float:
    """Mann-Whitney AUC with ties counted half."""
    from scipy.stats import rankdata

    score = np.asarray(score, dtype=np.float64)
    pos, neg = int(label.sum()), int((~label).sum())
    if pos == 0 or neg == 0:
        return float("nan")
    ranks = rankdata(score)
    return float((ranks[label].sum() - pos * (pos + 1) / 2) / (pos * neg))


def pose_errors(poses: np.ndarray, pairs: np.ndarray, transforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and heading (deg) error of transforms mapping b's points into a's frame."""
    from stages.geometry.se3 import planar_pose_error

    return planar_pose_error(transforms, np.linalg.inv(poses[pairs[:, 0]]) @ poses[pairs[:, 1]])


# Where the corrected poses are doubtful: a short block of frames whose corrected poses the scans
# contradict at both ends with errors that cancel (one frame's heading off by 11-20 degrees on csail, the
# matched poses fitting the scans' lines 0.38-0.57 better than the corrected ones), is a glitch of the
# corrected log, not of the matcher; pairs touching such frames are left out of the pose figures marked
# "trusted".
GT_FIT_GAP = 0.2  # line fit (correlative.line_fit): the match's minus the corrected pose's
GT_MIN_FIT = 0.4  # the match must fit the scans at least this well
GT_MAX_BLOCK = 4  # frames between the two contradicted steps
GT_CANCEL_M, GT_CANCEL_DEG = 0.3, 3.0  # over the block, the chained matches and the corrected poses agree


def doubtful_ground_truth(points, poses: np.ndarray) -> np.ndarray:
    """Frames (sorted) whose corrected pose the consecutive scans contradict, as a block that its
    neighbours' corrected poses enclose consistently (see GT_FIT_GAP)."""
    from stages.geometry import correlative as co
    from stages.geometry.se3 import planar_pose_error
    from stages.geometry.sensor_settings import derive_settings, measure_scans
    from stages.geometry.submaps import voxelise_xy

    derived = derive_settings(measure_scans(points), points)
    p = co.params_from_settings(derived)
    scans = [voxelise_xy(np.asarray(s, dtype=np.float64)[:, :2], derived["voxel"]) for s in points]
    planar = np.asarray(poses, dtype=np.float64)[:, [0, 1, 3]][:, :, [0, 1, 3]]
    truth = np.linalg.inv(planar[:-1]) @ planar[1:]
    matched, contradicted = np.tile(np.eye(3), (len(truth), 1, 1)), np.zeros(len(truth), dtype=bool)
    for k in range(len(truth)):
        if len(scans[k]) == 0 or len(scans[k + 1]) == 0:
            continue
        fld = co.likelihood_field(scans[k], p)
        matched[k] = co.match(co.prepare_query(scans[k + 1], p), fld, p)["pose"]
        reach = float(np.linalg.norm(scans[k], axis=1).max())
        fit_truth, fit_match = co.line_fit(scans[k + 1], fld, np.stack([truth[k], matched[k]]), p.inlier_distance,
                                           reach)
        contradicted[k] = fit_match >= GT_MIN_FIT and fit_match - fit_truth > GT_FIT_GAP
    doubtful = set()
    steps = np.flatnonzero(contradicted)
    for a, b in zip(steps[:-1], steps[1:]):
        if b - a > GT_MAX_BLOCK:
            continue
        chained = np.eye(3)
        for k in range(a, b + 1):
            chained = chained @ matched[k]
        enclosing = np.linalg.inv(planar[a]) @ planar[b + 1]
        t_err, r_err = planar_pose_error(co.to_4x4(chained)[None], co.to_4x4(enclosing)[None])
        if t_err[0] <= GT_CANCEL_M and r_err[0] <= GT_CANCEL_DEG:
            doubtful.update(range(a + 1, b + 1))
    return np.array(sorted(doubtful), dtype=np.int64)


# --------------------------------------------------------------------------------------------------
# checks: prepare(points, poses) -> state (per-frame work); score(state, pairs) -> dict of arrays


def _icp_defaults():
    from schemas.config import IngestConfig, VerifyConfig

    return IngestConfig().model_dump(), VerifyConfig().model_dump()


def _icp_prepare(points, settings: dict) -> dict:
    from stages.geometry.scancontext import scan_context
    from stages.io.frames import finite_xyz, verification_cloud_of_finite
    clouds, scs = [], []
    for raw in points:
        pts = finite_xyz(raw)
        clouds.append(verification_cloud_of_finite(pts, np.linalg.norm(pts, axis=1), settings["verify_voxel"],
                                                   settings["max_range"], settings["normal_radius"],
                                                   settings["normal_max_nn"]))
        scs.append(scan_context(raw, settings["sc_rings"], settings["sc_sectors"], settings["max_range"]))
    return {"clouds": clouds, "sc": scs, "settings": settings}


def _icp_chunk(args) -> list[dict]:
    state, pairs = args
    try:
        from stages.geometry.icp import PreparedCloud, register_prepared, yaw_seeds_from_scan_context
    except ImportError:
        from stages.icp import PreparedCloud, register_prepared, yaw_seeds_from_scan_context
    import open3d as o3d

    o3d.utility.set_max_threads(1)
    s = state["settings"]
    prepared = {}

    def cloud(i):
        if i not in prepared:
            prepared[i] = PreparedCloud(*state["clouds"][i])
        return prepared[i]

    out = []
    for a, b in pairs:
        a, b = int(a), int(b)
        seeds = yaw_seeds_from_scan_context(state["sc"][b], state["sc"][a], extra=1)
        res = register_prepared(cloud(b), cloud(a), seeds, max_correspondence=s["max_correspondence"],
                                iterations=s["icp_iterations"], min_points=s["min_points"])
        out.append(res)
    return out


_STATE = None  # set before the worker pool forks, so the (large) per-frame state is not pickled per task


def _with_state(args):
    fn, chunk = args
    return fn((_STATE, chunk))


def _run_chunks(fn, state, pairs: np.ndarray, workers: int) -> list:
    global _STATE
    chunks = [pairs[k:k + 64] for k in range(0, len(pairs), 64)]
    if workers <= 1:
        results = [fn((state, c)) for c in chunks]
    else:
        _STATE = state
        try:
            with get_context("fork").Pool(workers) as pool:
                results = pool.map(_with_state, [(fn, c) for c in chunks])
        finally:
            _STATE = None
    return [r for chunk in results for r in chunk]


def check_icp(points, poses, pairs, workers: int, derived: bool = False) -> dict:
    """Today's verify on these pairs (calibrate's eps from the temporal neighbours included)."""
    ingest, verify = _icp_defaults()
    settings = {**ingest, **verify}
    if derived:
        from stages.geometry.sensor_settings import derive_settings, measure_scans

        derived_values = derive_settings(measure_scans(points))
        settings.update(verify_voxel=derived_values["voxel"], normal_radius=derived_values["normal_radius"],
                        min_points=derived_values["min_points"],
                        max_correspondence=derived_values["max_correspondence"])
    t0 = time.perf_counter()
    state = _icp_prepare(points, settings)
    # calibrate: eps_i = mean fitness of ok checks of i against j with 0 < |i - j| <= window
    window = 5
    frames = np.unique(pairs)
    temporal = {(min(i, j), max(i, j)) for i in frames.tolist() for j in range(i - window, i + window + 1)
                if j != i and 0 <= j < len(points)}
    temporal = np.array(sorted(temporal), dtype=np.int64)
    tres = _run_chunks(_icp_chunk, state, temporal, workers)
    prep_s = time.perf_counter() - t0
    sums, counts = np.zeros(len(points)), np.zeros(len(points))
    for (i, j), r in zip(temporal, tres):
        if r["ok"]:
            for k in (i, j):
                sums[k] += r["fitness"]
                counts[k] += 1
    eps = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    t0 = time.perf_counter()
    res = _run_chunks(_icp_chunk, state, pairs, workers)
    check_s = time.perf_counter() - t0
    ok = np.array([r["ok"] for r in res])
    score = np.array([r["fitness"] if r["ok"] else 0.0 for r in res])
    rmse = np.array([r["rmse"] if r["ok"] else 0.0 for r in res])
    transforms = np.stack([np.asarray(r["transform"], dtype=np.float64) for r in res])
    translation = np.linalg.norm(transforms[:, :3, 3], axis=1)
    eps_pair = np.nan_to_num(np.maximum(eps[pairs[:, 0]], eps[pairs[:, 1]]), nan=np.inf)
    threshold = np.maximum(eps_pair, settings["min_fitness"])
    accepted = ok & (score >= threshold) & (rmse <= settings["max_rmse"]) & (translation <= settings["max_translation"])
    reasons = {}
    for r in res:
        if not r["ok"]:
            key = r["reason"].split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
    return {"score": score, "ok": ok, "accepted": accepted, "transform": transforms, "prep_s": prep_s,
            "check_s": check_s, "reasons": reasons,
            "settings": {k: settings[k] for k in ("verify_voxel", "normal_radius", "min_points",
                                                   "max_correspondence", "min_fitness")}}


def _corr_prepare(points, link_min: float, radius: float, max_frames: int, params: dict | None = None,
                  link_handling: bool = True, voxel: float | None = None, link_voxel: float | None = None,
                  link_predict: float | None = None, oracle_poses: np.ndarray | None = None,
                  submap_refine: bool | None = None, bridge: bool | None = None) -> dict:
    """Per-frame work of the correlative check: settings, voxelised scans, temporal links, submap fields.

    link_handling: the links as calibrate leaves them (paircheck2d.settle_links: weak, ambiguous and over-long
    links fail, failed ones are repaired against submaps, the rest refined with the step prior); False: the
    scan-to-scan links, failed below link_min only. voxel: ingest.planar_voxel (None: derived); link_voxel:
    the links registered at this voxel instead (an experiment: pairs at one grid, links at another);
    link_predict: verify.link_predict_min_fit (None: the default); submap_refine: verify.link_submap_refine
    (None: the default); bridge: verify.link_bridge (None: the default). oracle_poses: a ceiling, not a check: every
    link set to the corrected poses' step and held, so the submaps (and the graph tier's odometry) are as good
    as the ground truth makes them."""
    from types import SimpleNamespace

    import pyarrow as pa

    from schemas.config import VerifyConfig
    from stages.geometry import correlative as co
    from stages.geometry.link_reasons import STEP_MEASURED, step_kinds
    from stages.geometry.paircheck2d import (append_check_row, bridge_links, planar_schema, is_predicted,
                                             settle_links)
    from stages.geometry.sensor_settings import derive_settings, measure_scans
    from stages.geometry.submaps import voxelise_xy

    measured = measure_scans(points)
    derived = derive_settings(measured, points, voxel=voxel)
    p = co.params_from_settings(derived, **(params or {}))
    scans = [voxelise_xy(np.asarray(s, dtype=np.float64)[:, :2], derived["voxel"]) for s in points]
    queries = [co.prepare_query(s, p) for s in scans]
    pair_state = derived, p, scans, queries
    if link_voxel is not None:
        derived = derive_settings(measured, points, voxel=link_voxel)
        p = co.params_from_settings(derived, **(params or {}))
        scans = [voxelise_xy(np.asarray(s, dtype=np.float64)[:, :2], derived["voxel"]) for s in points]
        queries = [co.prepare_query(s, p) for s in scans]
    found = [co.match(queries[k + 1], co.likelihood_field(scans[k], p), p) for k in range(len(scans) - 1)]
    # the temporal registrations calibrate computes (k+1 into k), as a link table
    rows = {name: [] for name in planar_schema().names}
    for k, m in enumerate(found):
        append_check_row(rows, k, k + 1, m, "likelihood")
    weak = [value < link_min for value in rows["likelihood"]]  # --link-min; settle_links gates at LINK_MIN_SCORE
    rows["ok"] = [ok and not w for ok, w in zip(rows["ok"], weak)]
    rows["reason"] = [reason or ("weak registration" if w else "") for reason, w in zip(rows["reason"], weak)]
    table = pa.table(rows, schema=planar_schema())
    if link_handling:  # as calibrate_planar
        store = SimpleNamespace(frames=len(scans), scan=scans.__getitem__, params=p,
                                meta={"sensor_settings": derived})
        defaults = VerifyConfig()
        refined = defaults.link_submap_refine if submap_refine is None else submap_refine
        table, _ = settle_links(store, table, defaults.link_repair, defaults.link_step_prior,
                                predict_min_fit=defaults.link_predict_min_fit if link_predict is None else link_predict,
                                # as calibrate: against submaps as large as those the pairs are checked with
                                refine_radius=radius if refined else 0.0, refine_max_frames=max_frames if refined else 0)
        if defaults.link_bridge if bridge is None else bridge:
            table, _ = bridge_links(table)
    poses = np.array(table.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    links = poses[:, [0, 1, 3]][:, :, [0, 1, 3]] if len(poses) else np.zeros((0, 3, 3))
    link_ok = table.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    guessed = is_predicted(table)  # these carry the odometry but end the submaps, as in calibrate (write_submaps)
    kinds = step_kinds(table)
    if oracle_poses is not None:
        steps = np.linalg.inv(oracle_poses[:-1]) @ oracle_poses[1:]
        links = steps[:, [0, 1, 3]][:, :, [0, 1, 3]]
        link_ok, guessed = np.ones(len(links), dtype=bool), np.zeros(len(links), dtype=bool)
        kinds = np.full(len(links), STEP_MEASURED)
    derived, p, scans, queries = pair_state
    return {"p": p, "derived": derived, "scans": scans, "queries": queries, "links": links, "link_ok": link_ok,
            "submap_ok": link_ok & ~guessed, "step_kinds": kinds, "links_predicted": int(guessed.sum()),
            "radius": radius, "max_frames": max_frames, "fields": {},
            "link_score": np.array([m["likelihood"] for m in found])}


def _corr_submap(state, i: int, radius: float | None = None, max_frames: int | None = None) -> np.ndarray:
    """Frame i's submap points, as calibrate writes them (cached per frame); radius / max_frames other than the
    state's: a second submap of the frame (the polish submaps)."""
    from stages.geometry.submaps import build_submap

    radius = state["radius"] if radius is None else radius
    max_frames = state["max_frames"] if max_frames is None else max_frames
    key = ("submap", i) if (radius, max_frames) == (state["radius"], state["max_frames"]) else \
        ("submap", i, radius, max_frames)
    if key not in state["fields"]:
        state["fields"][key], _ = build_submap(i, state["scans"], state["links"], state["submap_ok"],
                                               radius=radius, max_frames=max_frames,
                                               voxel=state["derived"]["voxel"])
    return state["fields"][key]


def _corr_field(state, i: int):
    from stages.geometry import correlative as co

    if i not in state["fields"]:
        state["fields"][i] = co.likelihood_field(_corr_submap(state, i), state["p"])
    return state["fields"][i]


def _corr_query(state, i: int):
    from stages.geometry import correlative as co

    if state["query"] == "scan":
        return state["queries"][i]
    key = ("q", i)
    if key not in state["fields"]:
        state["fields"][key] = co.prepare_query(_corr_submap(state, i), state["p"])
    return state["fields"][key]


def graph_keeps(state, pairs: np.ndarray, transform: np.ndarray, strong: np.ndarray, weak: np.ndarray,
                check: str, order: str, max_gaps: int) -> np.ndarray:
    """(P,) bool: the pairs, strong or weak, that the robust pose graph accepts, as verify.graph_keeps does in a
    run's first epoch (posegraph.keep_pairs): the odometry chained from the temporal links (what the run knows,
    not the corrected poses), no earlier closures, the consistency stage's default method and noise settings."""
    from pipeline.plan import SEED_CHECK_KEYS
    from schemas.config import ConsistencyConfig
    from stages.geometry import correlative as co
    from stages.geometry.posegraph import chain_odometry, keep_pairs

    n = len(state["scans"])
    links = np.stack([co.to_4x4(link) for link in state["links"]]) if len(state["links"]) else np.zeros((0, 4, 4))
    runs = np.zeros(n, np.int64)
    odometry, gaps = chain_odometry(n, np.arange(n - 1), np.arange(1, n), links, state["link_ok"], runs=runs,
                                    max_gap=n)
    settings = ConsistencyConfig().model_dump(include=SEED_CHECK_KEYS)
    earlier = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4, 4)))
    guessed = np.r_[0, state["step_kinds"]]  # the kind of the step into each frame: predicted, bridged
    return keep_pairs(settings, odometry, gaps, runs, earlier, pairs, transform, strong, weak, check, order,
                      max_gaps, guessed)[0]


LINK_DRIFT_TRAVEL = 20.0  # metres: about the span of two submaps of verify.submap_radius


def link_figures(state, poses: np.ndarray) -> dict:
    """How far the links the submaps are built from are off the corrected poses: held links more than
    POSE_OK_M / POSE_OK_DEG off, and the drift of the chain over LINK_DRIFT_TRAVEL metres of travel (from
    every 5th frame whose chain holds that far: median and 90th percentile of the translation and rotation
    error of the chained pose against the corrected one). A submap is as sharp as its chain."""
    from stages.geometry.se3 import planar_pose_error

    held = state["submap_ok"]
    links = np.tile(np.eye(4), (len(state["links"]), 1, 1))
    links[:, :2, :2], links[:, :2, 3] = state["links"][:, :2, :2], state["links"][:, :2, 2]
    k = np.arange(len(links))
    t_err, r_err = pose_errors(poses, np.stack([k, k + 1], axis=1), links)
    off = held & ((t_err > POSE_OK_M) | (r_err > POSE_OK_DEG))
    truth = np.linalg.inv(poses[:-1]) @ poses[1:]
    step = np.hypot(truth[:, 0, 3], truth[:, 1, 3])
    chains, trues = [], []
    for i in range(0, len(links), 5):
        chained, true, travel, k = np.eye(4), np.eye(4), 0.0, i
        while k < len(links) and held[k] and travel < LINK_DRIFT_TRAVEL:
            chained, true, travel, k = chained @ links[k], true @ truth[k], travel + step[k], k + 1
        if travel >= LINK_DRIFT_TRAVEL:
            chains.append(chained)
            trues.append(true)
    drift = np.stack(planar_pose_error(np.reshape(chains, (-1, 4, 4)), np.reshape(trues, (-1, 4, 4))), axis=1)
    q = (lambda col, at: round(float(np.quantile(drift[:, col], at)), 3)) if len(drift) else (lambda col, at: None)
    return {"links_held_off": int(off.sum()), "links_failed": int((~held).sum()),
            "link_drift_20m": {"chains": len(drift), "m_median": q(0, 0.5), "m_p90": q(0, 0.9),
                               "deg_median": q(1, 0.5), "deg_p90": q(1, 0.9)}}


def _value(res: dict, key: str) -> float:
    """A check result's score: likelihood, score (share within inlier_distance) or margin = likelihood minus
    the likelihood at the best other pose (what verify scores under the null rule, paircheck2d.submap_score)."""
    if not res["ok"]:
        return 0.0
    if key == "margin":
        return res["likelihood"] - res.get("second_likelihood", 0.0)
    return res[key]


def shared_view(state, poses: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(P,) share of b's submap points within inlier_distance of a's submap at the corrected relative pose,
    after point-to-line ICP from it (kept when it fits better and stays within 1 m / 5 degrees: the corrected
    poses are themselves off by up to a metre in places). What any scan matcher could find the two submaps to
    share: a 180-degree scanner that comes back the other way across an open square sees the other half of
    it, and then there is nothing to match."""
    from stages.geometry import correlative as co

    p = state["p"]
    out = np.zeros(len(pairs))
    for k, (a, b) in enumerate(pairs.tolist()):
        fld, src = _corr_field(state, a), _corr_query(state, b).points
        if fld.size < p.min_points or len(src) < p.min_points:
            continue
        gt = co.to_3x3(np.linalg.inv(poses[a]) @ poses[b])
        refined = co.icp_point_to_line(src, fld, gt, p.inlier_distance, p.icp_iterations)
        step = np.linalg.inv(gt) @ refined
        near = np.hypot(*step[:2, 2]) <= 1.0 and abs(np.degrees(np.arctan2(step[1, 0], step[0, 0]))) <= 5.0
        candidates = np.stack([gt, refined]) if near else gt[None]
        out[k] = float((co._field_values(src, fld, candidates, p) >= p.inlier_likelihood).mean(axis=1).max())
    return out


def both_ways_agree(state, pairs: np.ndarray, transform: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(P,) bool: for the pairs in rows, a's submap searched into b's finds the inverse of the pair's pose (b into
    a) within POSE_OK_M / POSE_OK_DEG; False elsewhere."""
    from stages.geometry import correlative as co

    out = np.zeros(len(pairs), dtype=bool)
    for k in np.flatnonzero(rows).tolist():
        a, b = pairs[k]
        back = co.match(_corr_query(state, a), _corr_field(state, b), state["p"])
        if back["ok"]:
            step = np.linalg.inv(transform[k]) @ np.linalg.inv(co.to_4x4(back["pose"]))
            angle = abs(np.degrees(np.arctan2(step[1, 0], step[0, 0])))
            out[k] = np.hypot(step[0, 3], step[1, 3]) <= POSE_OK_M and angle <= POSE_OK_DEG
    return out


def _corr_chunk(args) -> list[dict]:
    """Pairs (a, b): b's scan searched against a's submap (mirror: b's scan mirrored, the null)."""
    from stages.geometry import correlative as co

    state, chunk = args
    pairs, mirror = chunk[:, :2], bool(chunk[0, 2]) if len(chunk) else False
    out = []
    for a, b in pairs.tolist():
        query = _corr_query(state, b)
        if mirror:
            query = co.prepare_query(co.mirrored(query.points), state["p"])
        res = co.match(query, _corr_field(state, a), state["p"])
        if state.get("symmetric") and res["ok"]:  # a's submap into b's as well: both must agree
            back = _corr_query(state, a)
            if mirror:
                back = co.prepare_query(co.mirrored(back.points), state["p"])
            other = co.match(back, _corr_field(state, b), state["p"])
            for key in ("score", "likelihood"):
                res[key] = min(res[key], other[key]) if other["ok"] else 0.0
            res["second_likelihood"] = max(res.get("second_likelihood", 0.0), other.get("second_likelihood", 0.0))
        res["transform"] = co.to_4x4(res["pose"])
        out.append(res)
    return out


def check_correlative(points, poses, pairs, workers: int, null: str | None = None,
                      false_accept_rate: float | None = None, link_min: float | None = None,
                      radius: float | None = None, max_frames: int | None = None, null_pairs: int | None = None,
                      score_key: str | None = None, query: str = "submap", params: dict | None = None,
                      symmetric: bool = False, link_handling: bool = True,
                      weak_false_accept_rate: float | None = None, graph_weak: str | None = None,
                      graph_max_gaps: int | None = None, polish_radius: float | None = None,
                      polish_max_frames: int | None = None, both_ways: bool = False,
                      voxel: float | None = None, link_voxel: float | None = None,
                      link_predict: float | None = None, oracle_links: bool = False,
                      submap_refine: bool | None = None, bridge: bool | None = None) -> dict:
    """Arguments left None take the pipeline's defaults (schemas.config.VerifyConfig: null, false_accept_rate,
    null_pairs, submap_radius, submap_max_frames; search_window via MatchParams). null: mirror / far as
    verify.null; mirror-bench = the bench pairs themselves with the query mirrored."""
    from schemas.config import VerifyConfig
    from stages.geometry.paircheck2d import (LINK_MIN_SCORE, NULL_NEAR_WINDOW, NULL_SEED, far_apart, null_threshold,
                                             null_pairs as make_null)

    defaults = VerifyConfig()
    score_key = defaults.null_score if score_key is None else score_key
    link_min = LINK_MIN_SCORE if link_min is None else link_min
    null = defaults.null if null is None else null
    false_accept_rate = defaults.false_accept_rate if false_accept_rate is None else false_accept_rate
    null_pairs = defaults.planar_null_pairs if null_pairs is None else null_pairs
    radius = defaults.submap_radius if radius is None else radius
    max_frames = defaults.submap_max_frames if max_frames is None else max_frames
    params = {"window": defaults.search_window, **(params or {})}
    t0 = time.perf_counter()
    state = _corr_prepare(points, link_min, radius, max_frames, params, link_handling, voxel, link_voxel,
                          link_predict, poses if oracle_links else None, submap_refine, bridge)
    state["query"] = query
    state["symmetric"] = symmetric
    for i in np.unique(pairs).tolist():  # submaps (cached per frame, as calibrate would)
        _corr_field(state, i)
        _corr_query(state, i)
    prep_s = time.perf_counter() - t0
    flagged = np.concatenate([pairs, np.zeros((len(pairs), 1), np.int64)], axis=1)
    t0 = time.perf_counter()
    res = _run_chunks(_corr_chunk, state, flagged, workers)
    check_s = time.perf_counter() - t0
    view = shared_view(state, poses, pairs)  # every pair: the true ones matter, the false ones come free
    rng = np.random.default_rng(SEED + 1)
    n = len(points)
    if null == "mirror":  # as calibrate: half temporal neighbours, half far in time, the query mirrored
        sample = make_null(np.zeros(n, np.int64), NULL_NEAR_WINDOW, null_pairs, NULL_SEED)
        for i in np.unique(sample).tolist():
            _corr_field(state, i)
            _corr_query(state, i)
        null_in = np.concatenate([sample, np.ones((len(sample), 1), np.int64)], axis=1)
    elif null == "mirror-bench":  # the bench pairs themselves, the query mirrored: no rigid motion explains them
        sample = pairs[rng.choice(len(pairs), min(null_pairs, len(pairs)), replace=False)]
        null_in = np.concatenate([sample, np.ones((len(sample), 1), np.int64)], axis=1)
    else:  # "far", as calibrate: frames more than 10 apart in time, not mirrored (may hold true revisits)
        sample = make_null(np.zeros(n, np.int64), NULL_NEAR_WINDOW, null_pairs, NULL_SEED, "far")
        for i in np.unique(sample).tolist():
            _corr_field(state, i)
            _corr_query(state, i)
        null_in = np.concatenate([sample, np.zeros((len(sample), 1), np.int64)], axis=1)
    null_res = _run_chunks(_corr_chunk, state, null_in, workers)

    # both (verify.null_score = both): the margin is the score (ROC AUC) and the likelihood a second test,
    # each against its own null quantile
    first = "margin" if score_key == "both" else score_key
    null_scores = np.array([_value(r, first) for r in null_res])
    threshold = null_threshold(null_scores, false_accept_rate)
    ok = np.array([r["ok"] for r in res])
    score = np.array([_value(r, first) for r in res])
    accepted = ok & (score > threshold)
    extra = {}
    if null == "mirror":  # verify.graph_check's weak pairs: above the far half's threshold, for the pose graph to judge
        far_scores = null_scores[far_apart(sample, NULL_NEAR_WINDOW)]
        weak_rate = defaults.graph_false_accept_rate if weak_false_accept_rate is None else weak_false_accept_rate
        extra["threshold_far_half"] = round(null_threshold(far_scores, weak_rate), 4)
        extra["above_far_half"] = ok & (score > extra["threshold_far_half"])
    if score_key == "both":
        null_lik = np.array([_value(r, "likelihood") for r in null_res])
        likelihood_threshold = null_threshold(null_lik, false_accept_rate)
        accepted &= np.array([_value(r, "likelihood") for r in res]) > likelihood_threshold
        extra = {"threshold_likelihood": round(likelihood_threshold, 4),
                 "null_quantiles_likelihood": np.round(np.quantile(null_lik, [0.5, 0.9, 0.99, 1.0]), 4).tolist()}
    matched = np.stack([r["transform"] for r in res])
    transform = matched.copy()
    # verify.graph_check: the weak pairs (over the far half's threshold, under the null's) go to the pose graph too
    graph = defaults.graph_check if "above_far_half" in extra and score_key == "margin" else "off"
    graph_weak = defaults.graph_weak if graph_weak is None else graph_weak
    weak = extra["above_far_half"] & ~accepted if graph != "off" else np.zeros_like(accepted)
    t0, polish_s, polished = time.perf_counter(), 0.0, 0
    if defaults.polish_poses and query == "submap" and not symmetric:  # as verify: submap against submap
        from types import SimpleNamespace

        from stages.geometry.paircheck2d import polish_poses, slide_check

        rows = np.flatnonzero(accepted | weak)
        store = SimpleNamespace(frame=lambda i: _corr_submap(state, i, polish_radius, polish_max_frames),
                                params=state["p"])
        transform[rows] = polish_poses(store, pairs[rows], transform[rows])
        polish_s, polished = time.perf_counter() - t0, len(rows)
        if defaults.slide_window > state["p"].window:  # as verify: a pair that fits better beyond the window fails
            slid, _, _ = slide_check(store, pairs[rows], transform[rows], defaults.slide_window, defaults.slide_margin)
            extra["rejected_slid"] = int((slid & accepted[rows]).sum())
            accepted[rows[slid]], weak[rows[slid]] = False, False
    if graph != "off":
        t0 = time.perf_counter()
        max_gaps = defaults.graph_weak_max_gaps if graph_max_gaps is None else graph_max_gaps
        extra["graph_accepted"] = graph_keeps(state, pairs, transform, accepted, weak, graph, graph_weak, max_gaps)
        extra["graph"], extra["graph_weak"], extra["graph_max_gaps"] = graph, graph_weak, max_gaps
        extra["graph_s"] = round(time.perf_counter() - t0, 2)
    if both_ways and "above_far_half" in extra:  # a diagnostic: do the pairs' two directions agree on the pose?
        extra["both_ways_agree"] = both_ways_agree(state, pairs, transform, extra["above_far_half"])
    reasons = {}
    for r in res:
        if not r["ok"]:
            key = r["reason"].split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
    return {"score": score, "ok": ok, "accepted": accepted, "transform": transform, "transform_matched": matched,
            "prep_s": prep_s, "check_s": check_s, "polish_s": polish_s, "polished": polished, "reasons": reasons, "null": null,
            "threshold": round(threshold, 4), **extra, "shared_view": view,
            "inlier_share": np.array([r["score"] if r["ok"] else 0.0 for r in res]),
            "null_quantiles": np.round(np.quantile(null_scores, [0.5, 0.9, 0.99, 1.0]), 4).tolist(),
            "links_ok": round(float(state["link_ok"].mean()), 4), "links_predicted": state["links_predicted"],
            **link_figures(state, poses),
            "settings": {**state["derived"], "radius": radius, "max_frames": max_frames, "link_min": link_min,
                         "false_accept_rate": false_accept_rate, "score": score_key, "query": query, "symmetric": symmetric,
                         "window": state["p"].window, "angle_step_deg": state["p"].angle_step_deg}}


CHECKS = {"icp": check_icp, "icp_fine": lambda *a, **k: check_icp(*a, derived=True, **k),
          "correlative": check_correlative}


def view_figures(res: dict, poses: np.ndarray, pairs: np.ndarray, label: np.ndarray, kind: np.ndarray) -> dict:
    """How many true pairs share no view (shared_view: at the corrected pose their submaps share fewer points
    than half the random false pairs fit at the pose the check found for them), by heading difference; the
    ROC AUC on the true pairs that do share a view; and the best AUC a check could reach if every such pair
    outscored every false pair and the others scored like false pairs (they can only fit somewhere wrong)."""
    view, false = res["shared_view"], kind == "false"
    floor = float(np.median(res["inlier_share"][false]))
    blind = label & (view < floor)
    bins = heading_bin(heading_difference(_yaw(poses), pairs[:, 0], pairs[:, 1]))
    seen = (label & ~blind) | false
    share = float(blind.sum() / label.sum())
    return {"shared_view_floor": round(floor, 4), "true_no_shared_view": round(share, 4),
            "true_no_shared_view_by_heading": [round(float(blind[label & (bins == b)].mean()), 3)
                                               if (label & (bins == b)).any() else None for b in range(HEADING_BINS)],
            "true_shared_view_median": round(float(np.median(view[label])), 4),
            "roc_auc_shared_view": round(roc_auc(res["score"][seen], label[seen]), 4),
            "true_accepted_shared_view": round(float(res["accepted"][label & ~blind].mean()), 4),
            "roc_auc_bound": round(1.0 - 0.5 * share, 4)}


def evaluate(name: str, log: str, points, poses, workers: int, **kwargs) -> dict:
    pairs, label = make_pairs(poses)
    hard = make_hard_false(points, poses)
    kind = np.r_[np.where(label, "true", "false"), np.full(len(hard), "hard")]
    pairs, label = np.concatenate([pairs, hard]), np.r_[label, np.zeros(len(hard), bool)]
    res = CHECKS[name](points, poses, pairs, workers, **kwargs)
    t_err, r_err = pose_errors(poses, pairs, res["transform"])
    acc_true = res["accepted"] & label
    doubtful = doubtful_ground_truth(points, poses)
    trusted = ~np.isin(pairs, doubtful).any(axis=1)
    acc_trusted = acc_true & trusted
    pose_ok = (t_err <= POSE_OK_M) & (r_err <= POSE_OK_DEG)
    row = {
        "log": log, "check": name, "frames": len(points), "true_pairs": int(label.sum()),
        "false_pairs": int((kind == "false").sum()), "hard_false_pairs": int((kind == "hard").sum()),
        "roc_auc": round(roc_auc(res["score"][kind != "hard"], label[kind != "hard"]), 4),
        "roc_auc_hard": round(roc_auc(res["score"][kind != "false"], label[kind != "false"]), 4),
        "true_accepted": round(float(res["accepted"][label].mean()), 4),
        "false_accepted": round(float(res["accepted"][kind == "false"].mean()), 4),
        "hard_false_accepted": round(float(res["accepted"][kind == "hard"].mean()), 4),
        "accepted_true_pose_ok": (round(float(pose_ok[acc_true].mean()), 4) if acc_true.any() else None),
        "true_pose_ok_all": round(float(pose_ok[label].mean()), 4),
        "gt_doubtful_frames": doubtful.tolist(),
        "accepted_true_pose_ok_trusted": (round(float(pose_ok[acc_trusted].mean()), 4) if acc_trusted.any() else None),
        "true_pose_ok_all_trusted": round(float(pose_ok[label & trusted].mean()), 4) if (label & trusted).any() else None,
        "unscorable": round(float((~res["ok"]).mean()), 4),
        "pairs_per_s": round(len(pairs) / res["check_s"], 1), "prep_s": round(res["prep_s"], 2),
        "workers": workers, "unscorable_reasons": res.get("reasons", {}), "settings": res.get("settings", {}),
    }
    if "above_far_half" in res:  # what the pose graph of a run gets to judge (verify.graph_check)
        row["threshold_far_half"] = res["threshold_far_half"]
        for name_, sel in (("true", label), ("false", kind == "false"), ("hard_false", kind == "hard")):
            row[f"{name_}_above_far_half"] = round(float(res["above_far_half"][sel].mean()), 4)
    if "graph_accepted" in res:  # the default decision: the matcher's pairs and the weak ones, as the graph keeps them
        graph_true = res["graph_accepted"] & label
        row["graph"], row["graph_weak"], row["graph_s"] = res["graph"], res["graph_weak"], res["graph_s"]
        row["graph_max_gaps"] = res["graph_max_gaps"]
        for name_, sel in (("true", label), ("false", kind == "false"), ("hard_false", kind == "hard")):
            row[f"graph_{name_}_accepted"] = round(float(res["graph_accepted"][sel].mean()), 4)
        row["graph_accepted_true_pose_ok"] = round(float(pose_ok[graph_true].mean()), 4) if graph_true.any() else None
        row["graph_accepted_true_pose_ok_trusted"] = (round(float(pose_ok[graph_true & trusted].mean()), 4)
                                                      if (graph_true & trusted).any() else None)
        row["graph_accepted_true_within_1m"] = (round(float((t_err[graph_true] <= 1.0).mean()), 4)
                                                if graph_true.any() else None)
    if "both_ways_agree" in res:  # --both-ways: the weak true pairs, right or > 1 m off, and those that agree
        weak_true = res["above_far_half"] & ~res["accepted"] & label
        right, off = (t_err <= POSE_OK_M) & (r_err <= POSE_OK_DEG), t_err > 1.0
        agree = res["both_ways_agree"]
        row["both_ways"] = {"weak_true": int(weak_true.sum()), "right": int((weak_true & right).sum()),
                            "off_1m": int((weak_true & off).sum()), "agree": int((weak_true & agree).sum()),
                            "agree_right": int((weak_true & agree & right).sum()),
                            "agree_off_1m": int((weak_true & agree & off).sum()),
                            "weak_false_agree": int((res["above_far_half"] & ~res["accepted"] & ~label & agree).sum()),
                            "weak_false": int((res["above_far_half"] & ~res["accepted"] & ~label).sum())}
    if "rejected_slid" in res:  # verify.slide_window
        row["rejected_slid"] = res["rejected_slid"]
    if "transform_matched" in res:  # before verify.polish_poses
        t_m, r_m = pose_errors(poses, pairs, res["transform_matched"])
        matched_ok = (t_m <= POSE_OK_M) & (r_m <= POSE_OK_DEG)
        row["accepted_true_pose_ok_matched"] = round(float(matched_ok[acc_true].mean()), 4) if acc_true.any() else None
        row["accepted_true_within_1m_matched"] = round(float((t_m[acc_true] <= 1.0).mean()), 4) if acc_true.any() else None
        row["accepted_true_within_1m"] = round(float((t_err[acc_true] <= 1.0).mean()), 4) if acc_true.any() else None
        row["polish_ms_per_pair"] = round(1000 * res["polish_s"] / max(1, res.get("polished", 0)), 1)
    if "shared_view" in res:
        row.update(view_figures(res, poses, pairs, label, kind))
    for key in ("null", "threshold", "threshold_likelihood", "null_quantiles", "null_quantiles_likelihood", "links_ok",
                "links_predicted", "links_held_off", "links_failed", "link_drift_20m"):
        if key in res:
            row[key] = res[key]
    return row


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checks", default="icp,correlative")
    parser.add_argument("--logs", default=",".join(LOGS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--null", default=None, help="correlative: empirical null (mirror | far | mirror-bench; "
                        "default verify.null)")
    parser.add_argument("--far", type=float, default=None, help="correlative: false_accept_rate (default verify's)")
    parser.add_argument("--weak-far", type=float, default=None, help="correlative: the weak tier's false_accept_rate "
                        "on the null's far half (default verify's)")
    parser.add_argument("--graph-weak", default=None, help="correlative: together | after (verify.graph_weak; "
                        "default verify's)")
    parser.add_argument("--max-gaps", type=int, default=None, help="correlative: verify.graph_weak_max_gaps "
                        "(default verify's)")
    parser.add_argument("--score", default=None, help="correlative: likelihood | margin | both (margin "
                        "and likelihood each above its null quantile; default verify.null_score)")
    parser.add_argument("--scan-links", action="store_true", help="correlative: submaps chained along the "
                        "scan-to-scan links alone (no repair, no step prior), as before 2026-12-23")
    parser.add_argument("--radius", type=float, default=None, help="correlative: verify.submap_radius (default "
                        "verify's)")
    parser.add_argument("--max-frames", type=int, default=None, help="correlative: verify.submap_max_frames "
                        "(default verify's)")
    parser.add_argument("--polish-radius", type=float, default=None, help="correlative: submap radius of the "
                        "pose polish (default: the deciding submaps')")
    parser.add_argument("--polish-max-frames", type=int, default=None, help="correlative: submap frames of the "
                        "pose polish (default: the deciding submaps')")
    parser.add_argument("--voxel", type=float, default=None, help="correlative: ingest.planar_voxel (default: "
                        "derived from the ranges)")
    parser.add_argument("--link-voxel", type=float, default=None, help="correlative: the temporal links "
                        "registered at this voxel, the pairs at --voxel (an experiment)")
    parser.add_argument("--link-predict", type=float, default=None, help="correlative: "
                        "verify.link_predict_min_fit for the temporal links (default: the pipeline's)")
    parser.add_argument("--both-ways", action="store_true", help="correlative: also search a's submap into b's "
                        "for the pairs over the far half's threshold and count those whose two directions agree")
    parser.add_argument("--submap-refine", choices=("on", "off"), default=None, help="correlative: "
                        "verify.link_submap_refine for the temporal links (default: the pipeline's)")
    parser.add_argument("--bridge", choices=("on", "off"), default=None, help="correlative: verify.link_bridge "
                        "for the temporal links (default: the pipeline's)")
    parser.add_argument("--oracle-links", action="store_true", help="correlative: a ceiling, not a check: the "
                        "temporal links set to the corrected poses' steps, so the submaps are as good as the "
                        "ground truth makes them")
    parser.add_argument("--tag", default="", help="suffix of the check name in the results (variants)")
    args = parser.parse_args(argv)
    if not DATA.is_dir():
        print(f"no CARMEN logs at {DATA}; nothing to do")
        return
    from bench.common import machine

    previous = json.loads(OUT.read_text()) if OUT.is_file() else {"rows": []}
    rows = previous["rows"]
    for log in args.logs.split(","):
        points, poses = parse_log(DATA / f"{log}-corrected.log.gz")
        for name in args.checks.split(","):
            kwargs = ({"null": args.null, "false_accept_rate": args.far, "link_handling": not args.scan_links,
                       "weak_false_accept_rate": args.weak_far, "graph_weak": args.graph_weak,
                       "graph_max_gaps": args.max_gaps, "radius": args.radius, "max_frames": args.max_frames,
                       "polish_radius": args.polish_radius, "polish_max_frames": args.polish_max_frames,
                       "both_ways": args.both_ways, "voxel": args.voxel,
                       "link_voxel": args.link_voxel, "link_predict": args.link_predict,
                       "oracle_links": args.oracle_links,
                       "submap_refine": None if args.submap_refine is None else args.submap_refine == "on",
                       "bridge": None if args.bridge is None else args.bridge == "on",
                       **({"score_key": args.score} if args.score else {})} if name == "correlative" else {})
            row = evaluate(name, log, points, poses, args.workers, **kwargs)
            row["check"] = name + args.tag
            rows = [r for r in rows if not (r["log"] == log and r["check"] == row["check"])] + [row]
            print(json.dumps({k: v for k, v in row.items() if k not in ("settings",)}), flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"machine": machine(), "rows": rows,
                               "command": "bench/bench_pairs_carmen.py " + " ".join(argv or sys.argv[1:])},
                              indent=1) + "\n")


if __name__ == "__main__":
    main()
