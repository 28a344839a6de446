"""Evaluation metrics for place recognition against ground-truth poses.

Everything here takes plain numpy values and scales to N ~ 100k frames: neighbourhoods come from a
KD-tree (scipy) or a flat faiss index, and set membership is tested on sorted int64 pair keys
(q * N + r), never on an N x N matrix.

Conventions: frame i = position in time order; `runs` (N,) labels which recording a frame belongs to
(None = one run); a frame's temporal window |i - j| <= w only applies to frames of the same run.
Ground truth is kept as CSR: the neighbours of frame q are gt_indices[gt_indptr[q]:gt_indptr[q + 1]],
sorted ascending.
"""
from __future__ import annotations

import math

import numpy as np

HEADING_BIN_WIDTH = math.pi / 4  # 8 bins of 45 deg
DIVERSE_BINS = (1, 2, 3, 4, 5, 6)  # 45..315 deg: not roughly the same heading as the query


# --------------------------------------------------------------------------- helpers
def _as_runs(runs, n: int) -> np.ndarray:
    if runs is None:
        return np.zeros(n, dtype=np.int64)
    runs = np.asarray(runs).reshape(-1)
    if runs.shape[0] != n:
        raise ValueError(f"runs has {runs.shape[0]} entries for {n} frames")
    return runs


def _temporally_excluded(i: np.ndarray, j: np.ndarray, runs: np.ndarray, window: int) -> np.ndarray:
    """True where j is i itself or within the temporal window of i in the same run."""
    return (i == j) | ((np.abs(i - j) <= window) & (runs[i] == runs[j]))


def _pair_keys(rows: np.ndarray, cols: np.ndarray, n: int) -> np.ndarray:
    return rows.astype(np.int64) * np.int64(n) + cols.astype(np.int64)


def _gt_keys(gt_indptr: np.ndarray, gt_indices: np.ndarray) -> tuple[np.ndarray, int]:
    """Sorted keys of all ground-truth pairs (q, g) and N."""
    gt_indptr = np.asarray(gt_indptr, dtype=np.int64)
    gt_indices = np.asarray(gt_indices, dtype=np.int64)
    n = gt_indptr.shape[0] - 1
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(gt_indptr))
    keys = _pair_keys(rows, gt_indices, n)
    # ground_truth_neighbours already yields sorted keys: sort only other CSR input
    if keys.size > 1 and not np.all(keys[1:] >= keys[:-1]):
        keys = np.sort(keys)
    return keys, n


def _is_member(keys: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    if sorted_keys.size == 0:
        return np.zeros(keys.shape, dtype=bool)
    pos = np.searchsorted(sorted_keys, keys)
    pos = np.minimum(pos, sorted_keys.size - 1)
    return sorted_keys[pos] == keys


def _hits(retrieved: np.ndarray, gt_indptr, gt_indices) -> tuple[np.ndarray, int]:
    """(N, K) bool: retrieved[q, r] is a ground-truth neighbour of q (-1 padding never is)."""
    sorted_keys, n = _gt_keys(gt_indptr, gt_indices)
    retrieved = np.asarray(retrieved, dtype=np.int64)
    if retrieved.ndim != 2 or retrieved.shape[0] != n:
        raise ValueError(f"retrieved must be (N, K) with N = {n}, got {retrieved.shape}")
    rows = np.broadcast_to(np.arange(n, dtype=np.int64)[:, None], retrieved.shape)
    valid = retrieved >= 0
    hits = np.zeros(retrieved.shape, dtype=bool)
    hits[valid] = _is_member(_pair_keys(rows[valid], retrieved[valid], n), sorted_keys)
    return hits, n


def _heading_bins(yaw_from: np.ndarray, yaw_to: np.ndarray) -> np.ndarray:
    """Bin 0..7 of the heading difference (yaw_to - yaw_from) wrapped into [0, 2 pi)."""
    d = np.mod(np.asarray(yaw_to, dtype=np.float64) - np.asarray(yaw_from, dtype=np.float64),
               2.0 * math.pi)
    # mod can round a tiny negative difference up to exactly 2 pi: % 8 folds that back to bin 0
    return np.floor(d / HEADING_BIN_WIDTH).astype(np.int64) % 8


# --------------------------------------------------------------------------- ground truth
def ground_truth_neighbours(positions, radius: float, exclude_window: int, runs=None
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Frames within `radius` metres of each frame (Euclidean, <= radius), as CSR (indptr, indices).

    Excludes the frame itself and frames with |i - j| <= exclude_window in the same run, so only
    revisits count as ground truth. indptr is (N+1,) int64, indices int64 sorted within each row.
    """
    from scipy.spatial import cKDTree

    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2:
        raise ValueError(f"positions must be (N, 2|3), got {positions.shape}")
    n = positions.shape[0]
    runs = _as_runs(runs, n)
    if n < 2:
        return np.zeros(n + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    pairs = cKDTree(positions).query_pairs(float(radius), output_type="ndarray").astype(np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    keep = ~_temporally_excluded(i, j, runs, int(exclude_window))
    i, j = i[keep], j[keep]
    # both directions, sorted by (row, col) through one int64 key (faster than lexsort)
    keys = np.sort(np.concatenate([_pair_keys(i, j, n), _pair_keys(j, i, n)]))
    rows, cols = np.divmod(keys, np.int64(n))
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    return indptr, cols


# --------------------------------------------------------------------------- retrieval
def retrieve(descriptors, k: int, exclude_window: int, runs=None) -> tuple[np.ndarray, np.ndarray]:
    """Top-k nearest frames in descriptor space (faiss IndexFlatL2), best first.

    `descriptors` is an (N, D) array or a neighbours.DescriptorSpace (a shortlist re-ranked by an exact
    distance, e.g. Scan Context). Skips the frame itself and its temporal window (same run,
    |i - j| <= exclude_window). Returns (N, k) int64 indices and (N, k) float32 distances (L2, not
    squared, or the re-ranker's; inf past its shortlist); rows with fewer than k admissible frames are
    padded with index -1 and distance inf.
    """
    import faiss

    from stages.retrieval.neighbours import as_space

    space = as_space(descriptors)
    x = np.ascontiguousarray(np.asarray(space.vectors, dtype=np.float32))
    if x.ndim != 2:
        raise ValueError(f"descriptors must be (N, D), got {x.shape}")
    n, dim = x.shape
    runs = _as_runs(runs, n)
    k = int(k)
    window = max(int(exclude_window), 0)
    out_idx = np.full((n, k), -1, dtype=np.int64)
    out_dist = np.full((n, k), np.inf, dtype=np.float32)
    if n == 0 or k <= 0:
        return out_idx, out_dist
    if not np.all(np.isfinite(x)):
        raise ValueError("descriptors contain NaN or inf")
    # at most 2w + 1 results (self and the window) get dropped, so this many always suffice
    width = max(k, space.fetch)
    fetch = min(n, width + 2 * window + 1)
    index = faiss.IndexFlatL2(dim)
    index.add(x)
    sq_dist, idx = index.search(x, fetch)
    idx = idx.astype(np.int64)
    rows = np.arange(n, dtype=np.int64)[:, None]
    valid = idx >= 0
    safe = np.where(valid, idx, 0)
    valid &= ~_temporally_excluded(np.broadcast_to(rows, idx.shape), safe, runs, window)
    # move admissible results to the front, keeping their rank order (stable sort)
    order = np.argsort(~valid, axis=1, kind="stable")[:, :width]
    take_ok = np.take_along_axis(valid, order, axis=1)
    take_idx = np.where(take_ok, np.take_along_axis(idx, order, axis=1), -1)
    take_dist = np.where(take_ok, np.sqrt(np.maximum(np.take_along_axis(sq_dist, order, axis=1), 0.0)), np.inf)
    take_idx, take_dist = space.ranked(rows[:, 0], take_idx, take_dist.astype(np.float32), k)
    out_idx[:, :take_idx.shape[1]] = take_idx
    out_dist[:, :take_idx.shape[1]] = take_dist
    return out_idx, out_dist


# --------------------------------------------------------------------------- recall
def recall_at_k(retrieved, gt_indptr, gt_indices, ks=(1, 5, 10)) -> dict:
    """Recall@k: share of queries (frames with >= 1 ground-truth neighbour) that have a
    ground-truth neighbour among their top-k retrievals.

    Returns {"recall@k": float for k in ks, "n_queries", "n_without_ground_truth",
    "per_frame_recall@10": (N,) float, 1.0 / 0.0 per query (top-min(10, K)), nan for non-queries}.
    Recall is nan when there are no queries.
    """
    hits, n = _hits(retrieved, gt_indptr, gt_indices)
    n_gt = np.diff(np.asarray(gt_indptr, dtype=np.int64))
    is_query = n_gt > 0
    n_queries = int(is_query.sum())
    width = hits.shape[1]
    out: dict = {}
    for k in ks:
        k = int(k)
        if k > width:
            raise ValueError(f"recall@{k} asked for, but only {width} retrievals per frame given")
        found = hits[:, :k].any(axis=1)
        out[f"recall@{k}"] = float(found[is_query].mean()) if n_queries else float("nan")
    out["n_queries"] = n_queries
    out["n_without_ground_truth"] = int(n - n_queries)
    per_frame = hits[:, : min(10, width)].any(axis=1).astype(np.float64)
    per_frame[~is_query] = np.nan
    out["per_frame_recall@10"] = per_frame
    return out


# --------------------------------------------------------------------------- heading diversity
def heading_diversity(retrieved, gt_indptr, gt_indices, yaws) -> dict:
    """TF-VPR heading diversity (HD).

    For query q with ground truth G_q, the top-|G_q| retrievals are taken (fewer if retrieved has
    fewer columns); each correct one (in G_q) gets the heading difference d = (yaw_r - yaw_q)
    wrapped into [0, 2 pi) and the bin floor(d / 45 deg) in 0..7. Bins 1..6 (45..315 deg) are the
    diverse ones; bins 0 and 7 are "roughly the same heading" (e.g. 350 vs 10 deg).
    HD_q = (distinct diverse bins hit) / 6.

    Returns hd_mean (mean over all queries, the paper's number), hd_mean_diverse_gt (mean over
    queries whose ground truth itself reaches >= 1 diverse bin; nan when none), n_queries,
    n_diverse_gt and per_frame_hd (N,) (nan for non-queries).
    """
    hits, n = _hits(retrieved, gt_indptr, gt_indices)
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    if yaws.shape[0] != n:
        raise ValueError(f"yaws has {yaws.shape[0]} entries for {n} frames")
    gt_indptr = np.asarray(gt_indptr, dtype=np.int64)
    gt_indices = np.asarray(gt_indices, dtype=np.int64)
    n_gt = np.diff(gt_indptr)
    is_query = n_gt > 0
    retrieved = np.asarray(retrieved, dtype=np.int64)

    # correct retrievals within each query's top-|G_q|
    rank = np.arange(hits.shape[1])[None, :]
    counted = hits & (rank < n_gt[:, None])
    q_idx, col = np.nonzero(counted)
    r_idx = retrieved[q_idx, col]
    bins_hit = np.zeros((n, 8), dtype=bool)
    bins_hit[q_idx, _heading_bins(yaws[q_idx], yaws[r_idx])] = True

    gt_rows = np.repeat(np.arange(n, dtype=np.int64), n_gt)
    gt_bins = np.zeros((n, 8), dtype=bool)
    gt_bins[gt_rows, _heading_bins(yaws[gt_rows], yaws[gt_indices])] = True

    diverse = list(DIVERSE_BINS)
    per_frame = bins_hit[:, diverse].sum(axis=1) / float(len(diverse))
    per_frame[~is_query] = np.nan
    diverse_gt = is_query & gt_bins[:, diverse].any(axis=1)
    n_queries = int(is_query.sum())
    n_diverse = int(diverse_gt.sum())
    return {
        "hd_mean": float(per_frame[is_query].mean()) if n_queries else float("nan"),
        "hd_mean_diverse_gt": float(per_frame[diverse_gt].mean()) if n_diverse else float("nan"),
        "n_queries": n_queries,
        "n_diverse_gt": n_diverse,
        "per_frame_hd": per_frame,
    }


# --------------------------------------------------------------------------- edges
def _as_pairs(pairs) -> np.ndarray:
    pairs = np.asarray(pairs, dtype=np.int64)
    if pairs.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise ValueError(f"pairs must be (E, 2), got {pairs.shape}")
    return pairs


def edge_correctness(pairs, positions, radius: float) -> np.ndarray:
    """(E,) bool: the two frames of an edge lie within `radius` metres (<=, as the ground truth)."""
    pairs = _as_pairs(pairs)
    positions = np.asarray(positions, dtype=np.float64)
    if pairs.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    gap = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
    return gap <= float(radius)


def edge_precision(pairs, positions, radius: float) -> dict:
    """Share of edges whose frames are within `radius` metres: {precision, n_edges, n_correct};
    precision is nan when there are no edges."""
    correct = edge_correctness(pairs, positions, radius)
    n_edges = int(correct.shape[0])
    n_correct = int(correct.sum())
    return {
        "precision": n_correct / n_edges if n_edges else float("nan"),
        "n_edges": n_edges,
        "n_correct": n_correct,
    }


def revisit_coverage(pairs, gt_indptr, gt_indices) -> dict:
    """Share of revisit frames (>= 1 ground-truth neighbour) touched by >= 1 correct edge.

    Edges are undirected: (i, j) covers i when j is in G_i and covers j when i is in G_j.
    Returns {share (nan when no revisit frames), n_revisit_queries, n_covered}.
    """
    pairs = _as_pairs(pairs)
    sorted_keys, n = _gt_keys(gt_indptr, gt_indices)
    is_revisit = np.diff(np.asarray(gt_indptr, dtype=np.int64)) > 0
    covered = np.zeros(n, dtype=bool)
    if pairs.shape[0]:
        a, b = pairs[:, 0], pairs[:, 1]
        covered[a[_is_member(_pair_keys(a, b, n), sorted_keys)]] = True
        covered[b[_is_member(_pair_keys(b, a, n), sorted_keys)]] = True
    n_revisit = int(is_revisit.sum())
    n_covered = int((covered & is_revisit).sum())
    return {
        "share": n_covered / n_revisit if n_revisit else float("nan"),
        "n_revisit_queries": n_revisit,
        "n_covered": n_covered,
    }


# --------------------------------------------------------------------------- trajectory
def rigid_alignment(source, target) -> tuple[np.ndarray, np.ndarray]:
    """Umeyama without scale: R (3,3), t (3,) minimising sum |R @ source_i + t - target_i|^2."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    cov = (target - mu_t).T @ (source - mu_s) / source.shape[0]
    u, _, vt = np.linalg.svd(cov)
    flip = np.eye(3)
    flip[2, 2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0  # no reflections
    rotation = u @ flip @ vt
    return rotation, mu_t - rotation @ mu_s


def absolute_trajectory_error(estimated, reference, align: bool = True) -> float:
    """RMSE (metres) of frame positions, after rigidly aligning `estimated` onto `reference`
    (Umeyama, no scale) when align=True. Poses are (N, 4, 4) sensor-to-world; nan when N = 0."""
    est = np.asarray(estimated, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"need two (N, 4, 4) pose arrays of one shape, "
                         f"got {est.shape} and {ref.shape}")
    if est.shape[0] == 0:
        return float("nan")
    p_est, p_ref = est[:, :3, 3], ref[:, :3, 3]
    if align:
        rotation, translation = rigid_alignment(p_est, p_ref)
        p_est = p_est @ rotation.T + translation
    return float(np.sqrt(np.mean(np.sum((p_est - p_ref) ** 2, axis=1))))
