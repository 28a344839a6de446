"""2D laser verification: temporal links, local submaps and the empirical-null threshold (calibrate), and the
correlative check of candidate pairs (verify).

Calibrate registers consecutive scans (scan k+1 into scan k, correlative search + ICP), chains the links into
a local submap per frame, and scores a sample of pairs that cannot be revisits, each frame's submap against
a *mirror image* of another frame's submap (the scene's statistics, but no rigid motion maps one onto the
other); the acceptance threshold is the (1 - false_accept_rate) quantile of those scores. Verify searches
the later frame's submap against the earlier frame's submap field. Every check records the mean likelihood
at the found pose and the margin over the best other pose; submap checks score the margin or the likelihood
(submap_score), and verify.null_score = both accepts a pair only when both beat their own null quantile; the
consecutive-scan links score likelihood.

Task dicts follow paircheck's FrameStore.tasks, so run_sharded shards, resumes and distributes the work.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa

from stages.geometry import correlative as co
from stages.geometry.link_reasons import BRIDGED_REASON, PREDICTED_REASON, is_predicted
from stages.geometry.submaps import build_submap, chain_links, se2, se2_inv

# A consecutive-scan registration scoring lower ends the submap chain there (CARMEN fhw / freiburg-campus:
# 2 % of the links score below 0.52 / 0.35, the ones > 0.3 m off the corrected poses mostly below 0.4).
LINK_MIN_SCORE = 0.45
# ... and so does one that fits little and hardly better than at another pose: a symmetric corridor turned by
# 180 degrees. On the four CARMEN logs 10 held links were turned more than 30 degrees, all scoring below 0.72
# with margins below 0.14; of the 23 links below 0.6 and 0.1, 6 were such turns, 10 more were over 0.3 m or 3
# degrees off and 7 were right.
LINK_AMBIGUOUS_SCORE = 0.6
LINK_AMBIGUOUS_MARGIN = 0.1
# A failed link is tried again scan against submap (repair_links): the submaps hold the neighbours up to
# LINK_REPAIR_MAX_FRAMES frames / LINK_REPAIR_RADIUS metres of travel on the far side, placed by the links
# that held; the repair must score LINK_MIN_SCORE and beat every other pose of its search by
# LINK_REPAIR_MIN_MARGIN (CARMEN, README "Links that hold where the scans do not": at 0.10 and 0.15 links
# turned 134-180 degrees got through on aces and fhw, and one such link on fhw put about 15 wrong closures in
# agreement with the odometry).
LINK_REPAIR_RADIUS = 5.0
LINK_REPAIR_MAX_FRAMES = 6
LINK_REPAIR_MIN_MARGIN = 0.2
# Links held by LINK_REPAIR_MIN_MARGIN or more say what step the robot takes between frames (their median
# translation); with fewer than LINK_STEP_MIN_CONFIDENT of them no step prior is applied.
LINK_STEP_MIN_CONFIDENT = 20
LINK_STEP_ICP_ITERATIONS = 20
LINK_STEP_CHUNK = 400  # links per executor task
# The prior settles a pose the scans leave open; it must not overrule them: a refined link whose scan lies
# worse on the previous scan's lines (correlative.line_fit, share of the points) by more than this keeps the
# searched pose. Where the robot stood still in a corridor the prior pulled the link to a whole step
# (unthinned aces: 3 links, and the submaps around them left 77 % of the true pairs' poses right, not 98 %); the
# links it fixed lie better on the lines (median 0.03-0.10 better on the four CARMEN logs). Links off by
# 0.3 m / 3 degrees, without -> 0.01 / 0.02 / 0.05 (thinned as the pipeline; README): aces 10 -> 9 / 6 / 6,
# csail 8 -> 4 / 4 / 6, fhw 0, freiburg-campus 75 -> 72 / 75 / 75.
LINK_STEP_MAX_FIT_DROP = 0.02
# A link longer than LINK_MAX_STEP_RATIO typical steps fails: no frame of the four CARMEN logs is more than
# 1.7 typical steps from the previous one, but held links of freiburg-campus jumped 2.25-2.62 m and a repair
# 4.1 m (its typical step is 1.06 m).
LINK_MAX_STEP_RATIO = 2.0
# A link still failed after the repair is predicted from its neighbours (predict_links): the mean step of up to
# LINK_PREDICT_NEIGHBOURS links that hold within two links of it, each side first.
LINK_PREDICT_NEIGHBOURS = 2
# A link refined against the submap of the frames before it (refine_links_against_submaps) keeps the refinement
# only within this of its own pose: farther, ICP left the basin the link's search found, and the link stays.
LINK_SUBMAP_MAX_SHIFT = 1.0  # metres
LINK_SUBMAP_MAX_TURN_DEG = 10.0
REASON_SETTINGS = {  # what a user can change when many frames fail for this reason
    "too few points": "ingest.planar_voxel (smaller) or verify.min_points",
    "weak registration": "verify.search_window (consecutive scans farther apart than the window?)",
    "implausible step": "ingest.min_spacing (frames unevenly spaced in travel?)",
    "did not converge": "verify.icp_iterations",
    "submaps share scans": "verify.submap_max_frames (smaller), or leave near-in-time pairs to the temporal labels",
    "no correspondences within max_correspondence": "verify.max_correspondence or ingest.verify_voxel",
}


def is_planar(meta: dict) -> bool:
    return bool((meta.get("sensor_settings") or {}).get("planar"))


PLANAR_COLUMNS = [("likelihood", pa.float32()), ("margin", pa.float32())]


def planar_schema() -> pa.Schema:
    """paircheck's CHECK_SCHEMA plus the planar check's likelihood and margin (0 where the check failed)."""
    from stages.geometry.paircheck import CHECK_SCHEMA

    schema = CHECK_SCHEMA
    for name, kind in PLANAR_COLUMNS:
        schema = schema.append(pa.field(name, kind))
    return schema


def null_rule(verify_cfg: dict) -> str:
    """What the null rule compares with the null's quantiles: margin, likelihood or both (each its own)."""
    return verify_cfg.get("null_score", "margin")


def submap_score(verify_cfg: dict) -> str:
    """What a submap check scores (the score column). Under the null rule: the margin (also for null_score =
    both, whose second test is the likelihood column), or the likelihood when null_score = likelihood. The
    margin is the mean likelihood at the found pose minus that at the best other pose of the search
    (correlative.match's second_likelihood). The CARMEN candidates that
    pass on likelihood alone but are wrong are corridors slid along their axis, symmetric rooms turned by 180
    degrees and small submaps that fit anywhere: all fit at several poses, a recognised place at one. On the
    full runs' candidates, at the mirror null's 0.002 quantile, the margin gave 98 % correct poses where the
    likelihood gave 64 % (csail) and 96 % (fhw), with more edges. The paper's eps rule compares candidates with
    the consecutive-scan links, scored by likelihood, so it keeps likelihood."""
    if verify_cfg.get("threshold_rule", "null") != "null" or null_rule(verify_cfg) == "likelihood":
        return "likelihood"
    return "margin"


def uses_correlative(meta: dict, verify_cfg: dict) -> bool:
    return meta.get("modality") == "lidar" and is_planar(meta) and verify_cfg["planar_matcher"] == "correlative"


def match_params(meta: dict, verify_cfg: dict) -> co.MatchParams:
    return co.params_from_settings(meta["sensor_settings"], window=float(verify_cfg["search_window"]))


class PlanarStore:
    """Planar scans from ingest (x, y of the verification clouds) and, once calibrate wrote them, submaps."""

    def __init__(self, frames_dir: Path, verify_cfg: dict, calibration_dir: Path | None = None):
        self.meta = json.loads((frames_dir / "meta.json").read_text())
        self.modality = "planar"
        self.offsets = np.load(frames_dir / "verify_offsets.npy")
        self.xyz = np.memmap(frames_dir / "verify_xyz.f32", dtype=np.float32, mode="r").reshape(-1, 3)
        self.params = match_params(self.meta, verify_cfg)
        self.max_frames = int(verify_cfg.get("submap_max_frames", 0))
        self.submap_score = submap_score(verify_cfg)
        self.kind, self.mirror = "scan", False
        self.schema = planar_schema()  # run_sharded reads the shards with it
        self.sub_offsets = self.sub_xy = None
        if calibration_dir is not None and (calibration_dir / "submap_offsets.npy").is_file():
            self.sub_offsets = np.load(calibration_dir / "submap_offsets.npy")
            self.sub_xy = np.memmap(calibration_dir / "submap_xy.f32", dtype=np.float32, mode="r").reshape(-1, 2)
            self.kind = "submap"

    @property
    def frames(self) -> int:
        return len(self.offsets) - 1

    def scan(self, i: int) -> np.ndarray:
        return np.array(self.xyz[int(self.offsets[i]):int(self.offsets[i + 1]), :2], dtype=np.float64)

    def frame(self, i: int) -> np.ndarray:
        if self.kind == "scan":
            return self.scan(i)
        return np.array(self.sub_xy[int(self.sub_offsets[i]):int(self.sub_offsets[i + 1])], dtype=np.float64)

    def using(self, kind: str, mirror: bool = False) -> "PlanarStore":
        self.kind, self.mirror = kind, mirror
        return self

    def tasks(self, pairs: np.ndarray, shard_pairs: int, params: dict) -> list[dict]:
        out = []
        # two submaps built from common scans match whatever the pose: such pairs are not checked (verify)
        min_gap = 2 * self.max_frames + 1 if self.kind == "submap" and not self.mirror else 0
        for start in range(0, len(pairs), shard_pairs):
            shard = pairs[start:start + shard_pairs]
            out.append({"modality": "planar", "pairs": shard, "mirror": self.mirror, "min_gap": min_gap,
                        "score": self.submap_score if self.kind == "submap" else "likelihood",
                        "frames": {int(i): self.frame(int(i)) for i in np.unique(shard)},
                        "match": self.params.__dict__})
        return out


def check_planar_shard(task: dict) -> pa.Table:
    """Pairs (a, b): b's points (mirrored for the null) searched against a's field; the pose maps b into a.

    likelihood = mean likelihood of b's points at the found pose, margin = that minus the mean likelihood at
    the best other pose of the search; score = one of them (task score); inliers = per mille of b's points
    within inlier_distance of a's points."""
    p = co.MatchParams(**task["match"])
    frames, fields, queries = task["frames"], {}, {}
    schema = planar_schema()
    rows = {name: [] for name in schema.names}
    for a, b in np.asarray(task["pairs"]).tolist():
        if abs(b - a) < task.get("min_gap", 0):
            res = {"ok": False, "reason": f"submaps share scans (|i - j| < {task['min_gap']})", "score": 0.0,
                   "likelihood": 0.0, "second_likelihood": 0.0, "pose": np.eye(3), "yaw": 0.0}
            append_check_row(rows, a, b, res, task.get("score", "likelihood"))
            continue
        if a not in fields:
            fields[a] = co.likelihood_field(frames[a], p)
        if b not in queries:
            pts = co.mirrored(frames[b]) if task["mirror"] else frames[b]
            queries[b] = co.prepare_query(pts, p)
        append_check_row(rows, a, b, co.match(queries[b], fields[a], p), task.get("score", "likelihood"))
    return pa.table(rows, schema=schema)


def append_check_row(rows: dict, a: int, b: int, res: dict, score: str) -> None:
    """One matcher result (correlative.match) as a row of planar_schema() in the column lists rows."""
    rows["src"].append(a)
    rows["dst"].append(b)
    rows["ok"].append(bool(res["ok"]))
    rows["reason"].append(res["reason"])
    margin = res["likelihood"] - res.get("second_likelihood", 0.0)
    rows["likelihood"].append(float(res["likelihood"]))
    rows["margin"].append(float(margin))
    rows["score"].append(float(margin if score == "margin" else res["likelihood"]))
    rows["inliers"].append(int(round(1000 * res["score"])))  # share within inlier_distance, per mille
    rows["rmse"].append(float("nan"))
    rows["yaw"].append(float(res["yaw"]))
    rows["relative_pose"].append(co.to_4x4(res["pose"]).reshape(16).tolist())


def with_relative_poses(table: pa.Table, poses: np.ndarray) -> pa.Table:
    """table with its relative_pose column set to poses (K, 4, 4 or K, 16) and its yaw column to their headings."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    for name, values in (("relative_pose", poses.reshape(-1, 16).tolist()),
                         ("yaw", np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))):
        column = table.schema.field(name)
        table = table.set_column(table.schema.get_field_index(name), column, pa.array(values, column.type))
    return table


POLISH_CHUNK = 200  # accepted pairs per executor task (polish, slide check)
# The slide check searches the accepted pose's heading +- this: a pair slid along a path or a corridor is turned
# by 0-0.7 degrees from the pose that fits it better (freiburg-campus).
SLIDE_TURN_DEG = 5.0


def polish_chunk(task: dict) -> list[list[float]]:
    """Executor task: each pair's (a, b) pose (4x4, b's frame into a's) polished against a's field
    (correlative.polish). Returns the 4x4 poses, flattened."""
    p = co.MatchParams(**task["match"])
    fields, out = {}, []
    for (a, b), pose in zip(task["pairs"], task["poses"]):
        if a not in fields:
            fields[a] = co.likelihood_field(task["frames"][a], p)
        out.append(co.to_4x4(co.polish(task["frames"][b], fields[a], co.to_3x3(pose), p)).reshape(16).tolist())
    return out


def slide_chunk(task: dict) -> list[list[float]]:
    """Executor task: per pair (a, b) and its pose, [mean likelihood of b's points at the pose, the best one over
    the task's (wide) window at headings within SLIDE_TURN_DEG of the pose's, that pose's distance from a]."""
    p = co.MatchParams(**task["match"])
    fields, out = {}, []
    for (a, b), pose in zip(task["pairs"], task["poses"]):
        if a not in fields:
            fields = {a: co.likelihood_field(task["frames"][a], p)}  # wide grids are large: one at a time
        query, pose = co.prepare_query(task["frames"][b], p), co.to_3x3(pose)
        here = float(co.mean_likelihood(query.points, fields[a], pose[None], p)[0])
        best, found = co.search_near_heading(query, fields[a], math.atan2(pose[1, 0], pose[0, 0]), p, SLIDE_TURN_DEG)
        out.append([here, best, float(np.hypot(*found[:2, 2]))])
    return out


def _map_accepted(chunk_fn, store: PlanarStore, pairs: np.ndarray, poses: np.ndarray, params: co.MatchParams,
                  executor=None) -> tuple[np.ndarray, list]:
    """chunk_fn over the accepted pairs (K, 2) and their poses (K, 4, 4) in tasks of POLISH_CHUNK pairs, sorted
    by frame a so that a task reuses a's field. Returns (order, the results in that order)."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    order = np.argsort(pairs[:, 0], kind="stable")
    tasks = []
    for lo in range(0, len(order), POLISH_CHUNK):
        rows = order[lo:lo + POLISH_CHUNK]
        chunk = pairs[rows]
        tasks.append({"pairs": chunk.tolist(), "poses": poses[rows].reshape(-1, 16).tolist(),
                      "frames": {int(i): store.frame(int(i)) for i in np.unique(chunk)}, "match": params.__dict__})
    done = executor.map(chunk_fn, tasks) if executor is not None else map(chunk_fn, tasks)
    return order, [row for chunk in done for row in chunk]


def polish_poses(store: PlanarStore, pairs: np.ndarray, poses: np.ndarray, executor=None) -> np.ndarray:
    """(K, 4, 4) the relative poses of accepted pairs (K, 2) polished against the store's frames (submaps in
    verify)."""
    order, done = _map_accepted(polish_chunk, store, pairs, poses, store.params, executor)
    out = np.array(poses, dtype=np.float64, copy=True).reshape(-1, 4, 4)
    out[order] = np.array(done, dtype=np.float64).reshape(-1, 4, 4)
    return out


def slide_check(store: PlanarStore, pairs: np.ndarray, poses: np.ndarray, window: float, margin: float,
                executor=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Accepted pairs (K, 2) searched again over +- window metres near their poses' headings (slide_chunk):
    (slid, gain, distance), each (K,): how much more the best pose of that search fits than the pair's pose
    (mean likelihood), how far from frame a it puts b, and whether that is beyond the store's search window
    with a gain over margin. Such a pair is a stretch of path or corridor that repeats, not one place."""
    if len(pairs) == 0:
        return np.zeros(0, dtype=bool), np.zeros(0), np.zeros(0)
    params = co.MatchParams(**{**store.params.__dict__, "window": float(window)})
    order, done = _map_accepted(slide_chunk, store, pairs, poses, params, executor)
    found = np.empty((len(order), 3))
    found[order] = np.asarray(done, dtype=np.float64).reshape(-1, 3)
    gain, distance = found[:, 1] - found[:, 0], found[:, 2]
    return (distance > store.params.window) & (gain > margin), gain, distance


def null_pairs(runs: np.ndarray, window: int, count: int, seed: int, kind: str = "mirror") -> np.ndarray:
    """Pairs for the empirical null, no ground truth needed.

    mirror: half temporal neighbours (the same place: only the mirror image makes them a non-match), half
    frames more than 2 windows apart, checked against a mirror image; mirror-far: only frames more than 2
    windows apart, against a mirror image; far: frames more than 2 windows apart as they are (the scene's own
    aliasing, but also the sequence's true revisits)."""
    rng = np.random.default_rng(seed)
    n = len(runs)
    if n < 2:
        return np.zeros((0, 2), dtype=np.int64)
    a = rng.integers(0, n, 2 * count)
    far = np.stack([a, rng.integers(0, n, 2 * count)], 1)
    far = far[far_apart(far, window)]
    if kind in ("far", "mirror-far"):
        return np.sort(far[:count], axis=1).astype(np.int64)
    near_b = np.clip(a + rng.integers(1, window + 1, 2 * count), 0, n - 1)
    near = np.stack([a, near_b], 1)[(near_b != a) & (runs[near_b] == runs[a])]
    half = min(len(near), count // 2)
    pairs = np.concatenate([near[:half], far[: count - half]])
    return np.sort(pairs, axis=1).astype(np.int64)


def far_apart(pairs: np.ndarray, window: int) -> np.ndarray:
    """(K,) bool: the pairs (K, 2) more than 2 windows apart in time, the null's far half."""
    return np.abs(pairs[:, 1] - pairs[:, 0]) > 2 * window


def null_threshold(scores: np.ndarray, false_accept_rate: float) -> float:
    """Score a pair must exceed so that at most false_accept_rate of the null pairs would pass."""
    scores = np.asarray(scores, dtype=np.float64)
    if len(scores) == 0:
        return float("inf")
    return float(np.quantile(scores, 1.0 - false_accept_rate))


def mark_weak_links(table: pa.Table) -> pa.Table:
    """Consecutive-scan registrations scoring below LINK_MIN_SCORE, or below LINK_AMBIGUOUS_SCORE with a
    margin below LINK_AMBIGUOUS_MARGIN, become failures (ok False, a reason)."""
    ok = table.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    score = table.column("score").to_numpy(zero_copy_only=False)
    margin = table.column("margin").to_numpy(zero_copy_only=False)
    weak = ok & (score < LINK_MIN_SCORE)
    ambiguous = ok & ~weak & (score < LINK_AMBIGUOUS_SCORE) & (margin < LINK_AMBIGUOUS_MARGIN)
    reasons = table.column("reason").to_pylist()
    reasons = [f"weak registration (score {s:.2f} < {LINK_MIN_SCORE})" if w else
               f"weak registration (score {s:.2f}, margin {m:.2f} < {LINK_AMBIGUOUS_MARGIN}: ambiguous)" if a else r
               for r, s, m, w, a in zip(reasons, score.tolist(), margin.tolist(), weak.tolist(), ambiguous.tolist())]
    return _fail_links(table, weak | ambiguous, reasons)


def _fail_links(table: pa.Table, failed: np.ndarray, reasons: list[str]) -> pa.Table:
    """The link table with ok False where failed, and the reasons column replaced."""
    ok = table.column("ok").to_numpy(zero_copy_only=False).astype(bool) & ~failed
    table = table.set_column(table.schema.get_field_index("ok"), "ok", pa.array(ok))
    return table.set_column(table.schema.get_field_index("reason"), "reason", pa.array(reasons, pa.string()))


def repair_links(store: PlanarStore, links: pa.Table, max_step: float = float("inf")) -> tuple[pa.Table, int]:
    """Failed consecutive-scan links registered again with more of the scene: scan k+1 against the submap of
    scan k and the frames before it, and scan k against the submap of k+1 and the frames after it (each built
    from the links that held on its side). A 180-degree scan shares too little with the next one after a
    sharp turn or in a doorway; the frames swept before it hold what the next scan sees. The better of the
    two by margin replaces the failure when it passes (LINK_MIN_SCORE, LINK_REPAIR_MIN_MARGIN); its reason
    says it was repaired; a repair longer than max_step metres is not kept. Returns (links, how many were
    repaired)."""
    n = store.frames
    src = links.column("src").to_numpy()
    ok = links.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    poses = np.array(links.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    chain, chain_ok = chain_links(n, src, poses, ok, planar=True)
    failed = np.flatnonzero(~ok)
    if len(failed) == 0:
        return links, 0
    scans = {i: store.scan(i) for i in range(n)}
    voxel = store.meta["sensor_settings"]["voxel"]
    p = store.params
    rows = {name: links.column(name).to_pylist() for name in links.schema.names}
    repaired = 0
    for row in failed.tolist():
        k = int(src[row])
        before, after = chain_ok.copy(), chain_ok.copy()
        before[k:], after[:k + 1] = False, False  # each submap only from the links on its own side
        tries = []
        for anchor, query, side, invert in ((k, k + 1, before, False), (k + 1, k, after, True)):
            pts, members = build_submap(anchor, scans, chain, side, radius=LINK_REPAIR_RADIUS,
                                        max_frames=LINK_REPAIR_MAX_FRAMES, voxel=voxel)
            if len(members) < 2:  # the scan alone: the scan-to-scan check already failed
                continue
            res = co.match(co.prepare_query(scans[query], p), co.likelihood_field(pts, p), p)
            if res["ok"]:
                pose = se2_inv(res["pose"]) if invert else res["pose"]  # the link maps scan k+1 into scan k
                tries.append((res["likelihood"] - res.get("second_likelihood", 0.0), res, pose))
        tries = [t for t in tries if t[1]["likelihood"] >= LINK_MIN_SCORE and t[0] >= LINK_REPAIR_MIN_MARGIN
                 and np.hypot(*t[2][:2, 2]) <= max_step]
        if not tries:
            continue
        margin, res, pose = max(tries, key=lambda t: t[0])
        rows["ok"][row] = True
        rows["reason"][row] = f"repaired against a submap (margin {margin:.2f})"
        rows["score"][row] = rows["likelihood"][row] = float(res["likelihood"])
        rows["margin"][row] = float(margin)
        rows["inliers"][row] = int(round(1000 * res["score"]))
        rows["yaw"][row] = float(np.arctan2(pose[1, 0], pose[0, 0]))
        rows["relative_pose"][row] = co.to_4x4(pose).reshape(16).tolist()
        repaired += 1
    return pa.table(rows, schema=links.schema), repaired


def refine_link_with_prior(scan: np.ndarray, query: np.ndarray, start: np.ndarray, reference: np.ndarray,
                           step: np.ndarray, weight: float, p: co.MatchParams) -> tuple[np.ndarray, float, float]:
    """Scan k+1 (query) refined into scan k from start (3x3) by point-to-line ICP with a prior of this weight
    toward step. Returns (refined 3x3, line fit at reference, line fit at refined): the fits say whether the
    refined pose lies on scan k's lines as well as the reference does (correlative.line_fit)."""
    fld = co.likelihood_field(scan, p)
    refined = co.icp_point_to_line(co._subsample(query, 256), fld, start, p.inlier_distance,
                                   LINK_STEP_ICP_ITERATIONS, np.asarray(step), weight)
    reach = float(np.linalg.norm(scan, axis=1).max()) if len(scan) else 0.0
    fit_reference, fit_refined = co.line_fit(query, fld, np.stack([reference, refined]), p.inlier_distance, reach)
    return refined, float(fit_reference), float(fit_refined)


def predict_links(store: PlanarStore, links: pa.Table, min_fit: float, max_step: float = float("inf")
                  ) -> tuple[pa.Table, int]:
    """Failed consecutive-scan links predicted by a constant-velocity model, as an odometry-free front end
    predicts its next scan: the mean translation of the neighbouring links that hold (LINK_PREDICT_NEIGHBOURS,
    within two links) with the matcher's own rotation, refined by point-to-line ICP with a prior toward that
    step. Only links that failed as ambiguous or too long: there the search fit the scans but slid along a
    corridor whose ends lie out of range, its rotation right and the translation left open by the walls
    (links that scored too little had the rotation wrong too, outdoors by 10-70 degrees). The prediction
    replaces the failure when the scan lies on the previous scan's lines at least min_fit times as well as at
    the matched pose (correlative.line_fit) and within max_step metres (CARMEN, README: predicted links).
    Returns (links, how many were predicted)."""
    if min_fit <= 0:
        return links, 0
    src = links.column("src").to_numpy()
    ok = links.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    poses = np.array(links.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    rows = {name: links.column(name).to_pylist() for name in links.schema.names}
    p = store.params
    count = 0
    reasons = links.column("reason").to_pylist()
    for row in np.flatnonzero(~ok).tolist():
        if not (reasons[row].startswith("implausible step") or reasons[row].endswith("ambiguous)")):
            continue  # only where the search fit the scans but slid: below LINK_MIN_SCORE the rotation is open too
        near = [j for j in (row - 1, row + 1, row - 2, row + 2)
                if 0 <= j < len(src) and ok[j] and abs(int(src[j]) - int(src[row])) <= 2]  # not predictions
        near = near[:LINK_PREDICT_NEIGHBOURS]
        if not near:
            continue
        step = np.mean(poses[near][:, :2, 3], axis=0)
        matched = co.to_3x3(poses[row])
        start = matched.copy()
        start[:2, 2] = step
        k = int(src[row])
        scan, query = store.scan(k), store.scan(k + 1)
        if len(scan) == 0 or len(query) == 0:
            continue
        refined, fit_matched, fit = refine_link_with_prior(scan, query, start, matched, step, 1.0, p)
        if fit < min_fit * fit_matched or fit <= 0 or float(np.hypot(*refined[:2, 2])) > max_step:
            continue
        rows["ok"][row] = True
        rows["reason"][row] = f"{PREDICTED_REASON} (line fit {fit:.2f}, matched {fit_matched:.2f})"
        rows["yaw"][row] = float(np.arctan2(refined[1, 0], refined[0, 0]))
        rows["relative_pose"][row] = co.to_4x4(refined).reshape(16).tolist()
        count += 1
    return pa.table(rows, schema=links.schema), count


def refine_links_against_submaps(store: PlanarStore, links: pa.Table, radius: float, max_frames: int,
                                 max_step: float = float("inf")) -> tuple[pa.Table, int]:
    """Every link that holds refined again, in time order, by point-to-line ICP of scan k+1 against the submap
    of scan k and the frames before it (radius metres of travel, max_frames frames), built from the links
    already refined: a scan-to-map front end, as Cartographer's local SLAM matches each scan against its
    submap. Two scans share a part of the scene; the frames swept before hold more of what the next one sees,
    so each link errs less and the errors do not add up along the chain the submaps and the odometry are built
    from (CARMEN, README: links refined against submaps). The refinement is kept when the scan lies on the
    submap's lines better than at the link's own pose, within LINK_SUBMAP_MAX_SHIFT / _MAX_TURN_DEG of it and
    max_step long. Predicted links are neither refined nor put into the submaps (write_submaps). Returns
    (links, how many were refined)."""
    n = store.frames
    src = links.column("src").to_numpy()
    ok = links.column("ok").to_numpy(zero_copy_only=False).astype(bool) & ~is_predicted(links)
    poses = np.array(links.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    chain, chain_ok = chain_links(n, src, poses, ok, planar=True)
    row_of = {int(k): r for r, k in enumerate(src.tolist())}
    scans = [store.scan(i) for i in range(n)]
    voxel = store.meta["sensor_settings"]["voxel"]
    p = store.params
    refined_count = 0
    for k in np.flatnonzero(chain_ok).tolist():
        before = chain_ok.copy()
        before[k:] = False  # the frames up to k, along the links refined so far
        pts, members = build_submap(k, scans, chain, before, radius=radius, max_frames=max_frames, voxel=voxel)
        query = scans[k + 1]
        if len(members) < 2 or len(query) < p.min_points:  # the scan alone: the link's own check
            continue
        fld = co.likelihood_field(pts, p)
        start = chain[k]
        refined = co.icp_point_to_line(co._subsample(query, 256), fld, start, p.inlier_distance, p.icp_iterations)
        reach = float(np.linalg.norm(pts, axis=1).max())
        fit_start, fit_refined = co.line_fit(query, fld, np.stack([start, refined]), p.inlier_distance, reach)
        step = se2_inv(start) @ refined
        if (fit_refined <= fit_start or np.hypot(*step[:2, 2]) > LINK_SUBMAP_MAX_SHIFT
                or abs(math.degrees(math.atan2(step[1, 0], step[0, 0]))) > LINK_SUBMAP_MAX_TURN_DEG
                or np.hypot(*refined[:2, 2]) > max_step):
            continue
        chain[k] = refined
        poses[row_of[k]] = co.to_4x4(refined)
        refined_count += 1
    return with_relative_poses(links, poses), refined_count


def bridge_links(links: pa.Table) -> tuple[pa.Table, int]:
    """Every link still failed, bridged at constant velocity: each stretch of failed links (in one run) gets the
    mean step, translation and heading, of the measured links on either side of it, flagged as a guess
    (BRIDGED_REASON, its failure in brackets). A failed link otherwise cuts the odometry: the pose graph holds the
    stretches on its two sides apart, and verify's weak pairs count as tied only where at most
    verify.graph_weak_max_gaps failed links lie between their frames, so on freiburg-campus, whose 60 failed
    links are spread over the drive, almost no revisit was. The robot did not stop there; the scans alone said too
    little (turns outdoors, scans of a few dozen points). A bridged step is a guess, so the pose graph gives it
    a guess's translation noise and a gap's heading noise (posegraph.GUESS_SIGMAS: a robot may turn on the
    spot), the submaps end there (write_submaps) and the loud-failure counts still count it failed
    (calibrate_planar).
    Links with no measured neighbour stay failed. Returns (links, how many were bridged)."""
    src = links.column("src").to_numpy()
    ok = links.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    measured = ok & ~is_predicted(links)
    poses = np.array(links.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    rows = {name: links.column(name).to_pylist() for name in links.schema.names}
    count, first = 0, 0
    while first < len(src):
        if ok[first]:
            first += 1
            continue
        last = first
        while last + 1 < len(src) and not ok[last + 1] and src[last + 1] == src[last] + 1:
            last += 1
        near = [j for j, end in ((first - 1, first), (last + 1, last))
                if 0 <= j < len(src) and measured[j] and abs(int(src[j]) - int(src[end])) == 1]  # same run
        if near:
            turns = np.arctan2(poses[near, 1, 0], poses[near, 0, 0])
            yaw = float(np.arctan2(np.sin(turns).sum(), np.cos(turns).sum()))  # the mean heading change
            x, y = np.mean(poses[near][:, :2, 3], axis=0)
            step = co.to_4x4(se2(float(x), float(y), yaw)).reshape(16).tolist()
            for row in range(first, last + 1):
                rows["ok"][row] = True
                rows["reason"][row] = f"{BRIDGED_REASON} ({rows['reason'][row] or 'failed'})"
                rows["yaw"][row] = yaw
                rows["relative_pose"][row] = step
                count += 1
        first = last + 1
    return pa.table(rows, schema=links.schema), count


def typical_step(links: pa.Table) -> np.ndarray | None:
    """(2,) the median translation of the links that beat every other pose by LINK_REPAIR_MIN_MARGIN, in the
    earlier scan's frame (about 1 m straight ahead on the CARMEN logs), or None with fewer than
    LINK_STEP_MIN_CONFIDENT of them. One step for the whole sequence: the median of the 6 confident links
    nearest in time, which follows the robot's speed, left more links off on aces unthinned (18 against 7 of
    439 off by 0.3 m or 3 degrees; 31 without a prior; csail 14 either way)."""
    ok = links.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    confident = ok & (links.column("margin").to_numpy(zero_copy_only=False) >= LINK_REPAIR_MIN_MARGIN)
    if confident.sum() < LINK_STEP_MIN_CONFIDENT:
        return None
    poses = np.array(links.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    return np.median(poses[confident][:, :2, 3], axis=0)


def refine_links_chunk(task: dict) -> list[tuple[list[float], bool]]:
    """Executor task: each link (k, 4x4 pose) refined by ICP of scan k+1 against scan k with the step prior.
    Returns [(4x4 pose flattened, True where the refined pose fit the scans too much worse, or moved farther
    than the task's max_step, and the link kept its pose)]."""
    p = co.MatchParams(**task["match"])
    out = []
    for k, pose in zip(task["src"], task["poses"]):
        planar = co.to_3x3(pose)
        refined, before, after = refine_link_with_prior(task["scans"][k], task["scans"][k + 1], planar, planar,
                                                        task["step"], task["weight"], p)
        # ICP can slide a link along a path past any plausible step, the prior notwithstanding (freiburg-campus:
        # a 1.07 m link, 0.12 m off the corrected poses, refined to 2.31 m): the step limit holds for it too
        too_long = float(np.hypot(*refined[:2, 2])) > task["max_step"]
        refused = bool(before - after > LINK_STEP_MAX_FIT_DROP or too_long)
        out.append((co.to_4x4(planar if refused else refined).reshape(16).tolist(), refused))
    return out


def apply_step_prior(store: PlanarStore, links: pa.Table, weight: float, executor=None,
                     max_step: float = float("inf")) -> tuple[pa.Table, dict]:
    """Every link that holds, refined again by ICP with a prior toward the sequence's typical step.

    In a corridor whose ends lie out of range two consecutive scans fit at every shift along it, and the
    search ended near no motion at all: on aces 40 of the 313 links were more than 0.3 m or 3 degrees off the
    corrected poses, most of them about 1 m short along a corridor. A link whose scan lies on the previous
    one's lines worse by more than LINK_STEP_MAX_FIT_DROP at the refined pose keeps its own (the robot stood
    still), and so does one refined to a step longer than max_step metres. Returns (links, summary)."""
    step = typical_step(links) if weight > 0 else None
    if step is None:
        return links, {"link_step_prior": None}
    ok = links.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    src = links.column("src").to_numpy()
    poses = links.column("relative_pose").to_pylist()
    rows = np.flatnonzero(ok)
    tasks = []
    for lo in range(0, len(rows), LINK_STEP_CHUNK):
        chunk = rows[lo:lo + LINK_STEP_CHUNK]
        ks = [int(src[r]) for r in chunk]
        tasks.append({"src": ks, "poses": [poses[r] for r in chunk], "step": step.tolist(), "weight": float(weight),
                      "max_step": float(max_step),
                      "scans": {j: store.scan(j) for k in ks for j in (k, k + 1)}, "match": store.params.__dict__})
    refined = executor.map(refine_links_chunk, tasks) if executor is not None else map(refine_links_chunk, tasks)
    moved, refused = [], 0
    for r, (pose, kept) in zip(rows.tolist(), (item for chunk in refined for item in chunk)):
        refused += kept
        moved.append(float(np.hypot(*(np.asarray(pose).reshape(4, 4)[:2, 3] -
                                       np.asarray(poses[r]).reshape(4, 4)[:2, 3]))))
        poses[r] = pose
    links = with_relative_poses(links, np.asarray(poses, dtype=np.float64))
    moved = np.asarray(moved)
    return links, {"link_step_prior": [round(float(v), 3) for v in step],
                   "links_moved_by_step_prior": int((moved > 0.1).sum()) if len(moved) else 0,
                   "links_kept_against_step_prior": int(refused)}


def mark_long_links(links: pa.Table, max_step: float) -> pa.Table:
    """Links that hold but move farther than max_step metres become failures (ok False, a reason)."""
    ok = links.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    poses = np.array(links.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    length = np.hypot(poses[:, 0, 3], poses[:, 1, 3]) if len(poses) else np.zeros(0)
    long = ok & (length > max_step)
    reasons = [f"implausible step ({d:.3f} m > {max_step:.3f} m)" if w else r
               for r, d, w in zip(links.column("reason").to_pylist(), length.tolist(), long.tolist())]
    return _fail_links(links, long, reasons)


def settle_links(store: PlanarStore, links: pa.Table, repair: bool, step_prior: float, executor=None,
                 predict_min_fit: float = 0.0, refine_radius: float = 0.0,
                 refine_max_frames: int = 0) -> tuple[pa.Table, dict]:
    """The consecutive-scan links as the submaps and the odometry use them: weak and ambiguous ones fail
    (mark_weak_links), so do those longer than LINK_MAX_STEP_RATIO typical steps (mark_long_links), the
    failures are tried again against submaps (repair_links, when repair), every link that holds is refined with
    the step prior (apply_step_prior, weight step_prior, within the same step limit), and those still failed
    are predicted from their refined neighbours (predict_links, when predict_min_fit > 0); last, every link
    that holds is refined against the submap of the frames before it (refine_links_against_submaps, when
    refine_radius > 0 and refine_max_frames > 0). Returns (links, summary)."""
    links = mark_weak_links(links)
    step = typical_step(links)
    max_step = float("inf") if step is None else LINK_MAX_STEP_RATIO * float(np.hypot(*step))
    if np.isfinite(max_step):
        links = mark_long_links(links, max_step)
    links, repaired = repair_links(store, links, max_step) if repair else (links, 0)
    links, summary = apply_step_prior(store, links, step_prior, executor, max_step)
    # after the prior: a corridor's neighbours otherwise hold their no-motion steps (aces, ingest.min_turn 30)
    links, predicted_count = predict_links(store, links, predict_min_fit, max_step)
    links, submap_refined = (refine_links_against_submaps(store, links, refine_radius, refine_max_frames, max_step)
                             if refine_radius > 0 and refine_max_frames > 0 else (links, 0))
    return links, {"links_repaired": repaired, "links_predicted": predicted_count,
                   "links_refined_against_submaps": submap_refined,
                   "link_max_step": round(max_step, 3) if np.isfinite(max_step) else None,
                   **summary}


def write_submaps(store: PlanarStore, links: pa.Table, radius: float, max_frames: int, out: Path) -> dict:
    """Every frame's submap from the chained links, voxelised, into out/submap_xy.f32 + submap_offsets.npy.
    Predicted links (predict_links) end a submap like failed ones: the odometry can carry a guess, a submap
    that the closures are matched against should not."""
    n = store.frames
    poses = np.array(links.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    ok = links.column("ok").to_numpy(zero_copy_only=False).astype(bool) & ~is_predicted(links)
    chain, chain_ok = chain_links(n, links.column("src").to_numpy(), poses, ok, planar=True)
    scans = [store.scan(i) for i in range(n)]
    offsets, sizes = [0], []
    with open(out / "submap_xy.f32", "wb") as f:
        for i in range(n):
            pts, members = build_submap(i, scans, chain, chain_ok, radius=radius, max_frames=max_frames,
                                        voxel=store.meta["sensor_settings"]["voxel"])
            f.write(pts.astype(np.float32).tobytes())
            offsets.append(offsets[-1] + len(pts))
            sizes.append(len(members))
    np.save(out / "submap_offsets.npy", np.asarray(offsets, dtype=np.int64))
    return {"submap_frames_median": float(np.median(sizes)) if sizes else 0.0,
            "links_ok_share": float(ok.mean()) if len(ok) else 0.0}


def reason_counts(table: pa.Table) -> dict[str, int]:
    counts: dict[str, int] = {}
    for ok, reason in zip(table.column("ok").to_pylist(), table.column("reason").to_pylist()):
        if not ok:
            key = reason.split(" (")[0] or "failed"
            counts[key] = counts.get(key, 0) + 1
    return counts


def failure_warning(what: str, failed_frames: int, frames: int, counts: dict[str, int]) -> str | None:
    """One line when more than 10 % of the frames could not be calibrated / verified, else None."""
    if frames == 0 or failed_frames <= 0.1 * frames or not counts:
        return None
    reason = max(counts, key=counts.get)
    setting = REASON_SETTINGS.get(reason, "the verify settings")
    return (f"{what}: {failed_frames} of {frames} frames ({100 * failed_frames / frames:.0f} %) failed, mostly "
            f"'{reason}' ({counts[reason]} checks); change {setting}")


NULL_NEAR_WINDOW = 5  # frames: the null's "near" half pairs a frame with one of its next 5
NULL_SEED = 0


def calibrate_planar(frames_dir: Path, verify_cfg: dict, out: Path, executor, progress=None) -> dict:
    """Links, submaps and the mirror-null threshold of a 2D laser sequence; writes temporal_checks.parquet (with
    the bridged links, verify.link_bridge), submap files and null_scores.npy into out. Returns {links (the
    measured links, a table), threshold, null_scores, summary}."""
    import pyarrow.parquet as pq

    from stages.geometry.paircheck import pairs_array, run_sharded

    runs = pq.read_table(frames_dir / "frames.parquet", columns=["run"]).column("run").to_numpy()
    store = PlanarStore(frames_dir, verify_cfg)
    n = store.frames
    k = np.arange(max(n - 1, 0))
    k = k[runs[k] == runs[k + 1]]
    links = run_sharded(store.using("scan"), pairs_array(k, k + 1), verify_cfg, out / "shards_links", executor,
                        progress, "consecutive scans")
    links, link_summary = settle_links(store, links, bool(verify_cfg["link_repair"]),
                                       float(verify_cfg["link_step_prior"]), executor,
                                       float(verify_cfg["link_predict_min_fit"]),
                                       *((float(verify_cfg["submap_radius"]), int(verify_cfg["submap_max_frames"]))
                                         if verify_cfg["link_submap_refine"] else (0.0, 0)))
    settled = links  # the failure counts below are of the measured links
    links, bridged = bridge_links(settled) if verify_cfg["link_bridge"] else (settled, 0)
    link_summary["links_bridged"] = bridged
    pq.write_table(links, out / "temporal_checks.parquet")
    summary = write_submaps(store, links, float(verify_cfg["submap_radius"]), int(verify_cfg["submap_max_frames"]),
                            out)
    kind = verify_cfg["null"]
    submaps = PlanarStore(frames_dir, verify_cfg, out).using("submap", mirror=kind.startswith("mirror"))
    pairs = null_pairs(runs, NULL_NEAR_WINDOW, int(verify_cfg["planar_null_pairs"]), NULL_SEED, kind)
    null = run_sharded(submaps, pairs, verify_cfg, out / "shards_null", executor, progress, f"null pairs ({kind})")
    null_ok = null.column("ok").to_numpy(zero_copy_only=False)
    values = {name: np.where(null_ok, null.column(name).to_numpy(zero_copy_only=False), 0.0).astype(np.float32)
              for name in ("score", "likelihood", "margin")}
    scores = values["score"]
    np.save(out / "null_scores.npy", scores)
    np.save(out / "null_likelihood.npy", values["likelihood"])
    np.save(out / "null_margin.npy", values["margin"])
    rate = float(verify_cfg["false_accept_rate"])
    threshold = null_threshold(scores, rate)
    thresholds = {name: null_threshold(values[name], rate) for name in ("likelihood", "margin")}
    # the far half alone (frames far apart in time, mirrored), at verify.graph_false_accept_rate: the weak pairs' bar
    thresholds["margin_far"] = null_threshold(values["margin"][far_apart(pairs, NULL_NEAR_WINDOW)],
                                              float(verify_cfg["graph_false_accept_rate"]))
    (out / "null_thresholds.json").write_text(json.dumps(thresholds))
    ok = settled.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    linked = np.zeros(n, dtype=bool)
    src = settled.column("src").to_numpy()
    linked[src[ok]] = True
    linked[src[ok] + 1] = True
    quantiles = {name: {q: round(float(np.quantile(v, q)), 4) for q in (0.5, 0.9, 0.99, 1.0 - rate)} if len(v) else {}
                 for name, v in values.items()}
    summary.update(null=kind, score=submaps.submap_score, null_score=null_rule(verify_cfg),
                   null_pairs=int(len(scores)), null_threshold=round(threshold, 4), null_quantiles=quantiles["score"],
                   null_threshold_likelihood=round(thresholds["likelihood"], 4),
                   null_threshold_margin=round(thresholds["margin"], 4),
                   null_threshold_margin_far=round(thresholds["margin_far"], 4),
                   null_quantiles_likelihood=quantiles["likelihood"], null_quantiles_margin=quantiles["margin"],
                   frames_unlinked=int((~linked).sum()), link_failures=reason_counts(settled), **link_summary,
                   sensor_settings=store.meta["sensor_settings"])
    return {"links": settled, "threshold": threshold, "thresholds": thresholds, "null_scores": scores, "summary": summary,
            "failed_frames": int((~linked).sum()), "frames": n}
