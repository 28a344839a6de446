"""Descriptor-space neighbours with faiss, and the per-frame thresholds tau_i of the expand step.

Search is chunked over queries so memory stays bounded (N = 100k); an exact flat index up to
`exact_max_frames`, HNSW above (sub-linear search, approximate)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from stages.learning.labels import CSR, csr_contains, csr_pairs


@dataclass(frozen=True)
class DescriptorSpace:
    """What retrieval searches: `vectors` under L2 (learned descriptors, VLAD), or, with `rerank`, a
    shortlist of L2 neighbours of the vectors re-ranked by an exact pair distance (Scan Context: ring keys,
    then the column-shift distance). Every function here takes either this or a plain (N, D) array."""
    vectors: np.ndarray
    rerank: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    shortlist: int = 0

    def __len__(self) -> int:
        return len(self.vectors)

    @property
    def fetch(self) -> int:
        """Vector neighbours needed per query before re-ranking (at least this many)."""
        return self.shortlist if self.rerank is not None else 0

    def ranked(self, rows: np.ndarray, idx: np.ndarray, dist: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Cut front-packed neighbour rows (-1 padded, vector order) to k columns, best first. With a
        re-ranker the first `shortlist` columns are re-ordered by the exact distance; later ones keep the
        vector order and get distance inf (they have no exact distance)."""
        if self.rerank is None:
            return idx[:, :k], dist[:, :k]
        s = min(self.shortlist, idx.shape[1])
        head, tail = idx[:, :s], idx[:, s:]
        exact = np.full(head.shape, np.inf, dtype=np.float32)
        ok = head >= 0
        exact[ok] = self.rerank(np.broadcast_to(np.asarray(rows)[:, None], head.shape)[ok], head[ok])
        order = np.argsort(exact, axis=1, kind="stable")
        head, exact = np.take_along_axis(head, order, axis=1), np.take_along_axis(exact, order, axis=1)
        idx = np.concatenate([head, tail], axis=1)[:, :k]
        dist = np.concatenate([exact, np.full(tail.shape, np.inf, dtype=np.float32)], axis=1)[:, :k]
        return idx, dist


def in_pair_chunks(rows: np.ndarray, cols: np.ndarray, chunk: int,
                   distance: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    """float32 distance(rows, cols) computed `chunk` pairs at a time (the re-rankers gather per-pair arrays)."""
    rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
    out = np.empty(len(rows), dtype=np.float32)
    for start in range(0, len(rows), chunk):
        out[start:start + chunk] = distance(rows[start:start + chunk], cols[start:start + chunk])
    return out


def as_space(descriptors) -> DescriptorSpace:
    return descriptors if isinstance(descriptors, DescriptorSpace) else DescriptorSpace(np.asarray(descriptors))


def knn(descriptors, k: int, exact_max_frames: int = 50_000, chunk: int = 4096,
        progress=None) -> tuple[np.ndarray, np.ndarray]:
    """(N, k) neighbour indices (-1 padded) and distances (L2, or the re-ranker's), self excluded."""
    import faiss

    space = as_space(descriptors)
    x = np.ascontiguousarray(space.vectors, dtype=np.float32)
    n, dim = x.shape
    k_search = min(max(k, space.fetch) + 1, n)
    if n <= exact_max_frames:
        index = faiss.IndexFlatL2(dim)
    else:
        index = faiss.IndexHNSWFlat(dim, 32)
        index.hnsw.efConstruction = 80
        index.hnsw.efSearch = max(64, 2 * k_search)
    index.add(x)
    indices = np.full((n, k), -1, dtype=np.int64)
    distances = np.full((n, k), np.inf, dtype=np.float32)
    starts = range(0, n, chunk)
    for start in (progress(starts, total=len(starts), desc="faiss search") if progress else starts):
        stop = min(start + chunk, n)
        dist, idx = index.search(x[start:stop], k_search)
        rows = np.arange(start, stop)[:, None]
        not_self = (idx != rows) & (idx >= 0)
        # keep the non-self hits of each row, in distance order
        order = np.argsort(~not_self, axis=1, kind="stable")[:, :max(k, space.fetch)]
        idx = np.take_along_axis(idx, order, axis=1)
        dist = np.take_along_axis(dist, order, axis=1)
        ok = np.take_along_axis(not_self, order, axis=1)
        dist = np.where(ok, np.sqrt(np.maximum(dist, 0)), np.inf)
        idx, dist = space.ranked(rows[:, 0], np.where(ok, idx, -1), dist, k)
        width = idx.shape[1]
        indices[start:stop, :width] = idx
        distances[start:stop, :width] = dist
    return indices, distances


def pair_distances(descriptors, rows: np.ndarray, cols: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """Distance of each (row, col) pair (L2, or the re-ranker's exact one), in chunks: N = 100k with 10
    neighbours would be 2 GB at once."""
    space = as_space(descriptors)
    if space.rerank is not None:
        return np.asarray(space.rerank(np.asarray(rows), np.asarray(cols)), dtype=np.float32)
    descriptors = space.vectors
    out = np.empty(len(rows), dtype=np.float32)
    for start in range(0, len(rows), chunk):
        a = descriptors[rows[start:start + chunk]].astype(np.float32)
        b = descriptors[cols[start:start + chunk]].astype(np.float32)
        out[start:start + chunk] = np.linalg.norm(a - b, axis=1)
    return out


def temporal_thresholds(descriptors, temporal: CSR, rule: str) -> np.ndarray:
    """tau_i = max | min | mean descriptor distance from i to its temporal neighbours (nan when none)."""
    rows, cols = csr_pairs(temporal)
    d = pair_distances(descriptors, rows, cols)
    n = len(temporal[0]) - 1
    tau = np.full(n, np.nan, dtype=np.float32)
    counts = np.diff(temporal[0])
    has = counts > 0
    if rule == "max":
        out = np.full(n, -np.inf, dtype=np.float32)
        np.maximum.at(out, rows, d)
    elif rule == "min":
        out = np.full(n, np.inf, dtype=np.float32)
        np.minimum.at(out, rows, d)
    elif rule == "mean":
        out = np.bincount(rows, weights=d, minlength=n).astype(np.float32) / np.maximum(counts, 1)
    else:
        raise ValueError(f"unknown tau rule {rule!r}")
    tau[has] = out[has]
    return tau


def feature_candidates(descriptors, temporal: CSR, not_negative: CSR, *, top_k: int,
                       tau_rule: str, max_per_frame: int, exclude_codes: np.ndarray | None = None,
                       exact_max_frames: int = 50_000, chunk: int = 4096, progress=None) -> dict:
    """Non-temporal neighbours closer than tau_i ("closer than at least one temporal neighbour" for max).

    Returns undirected pairs src < dst with their descriptor distance, nearest `max_per_frame` per query;
    pairs whose code src*N+dst is in `exclude_codes` (already decided) are skipped."""
    n = len(descriptors)
    tau = temporal_thresholds(descriptors, temporal, tau_rule)
    idx, dist = knn(descriptors, top_k, exact_max_frames, chunk, progress)
    rows = np.repeat(np.arange(n, dtype=np.int64), idx.shape[1])
    cols, d = idx.ravel(), dist.ravel()
    keep = (cols >= 0) & np.isfinite(d) & (d < np.repeat(np.nan_to_num(tau, nan=-np.inf), idx.shape[1]))
    rows, cols, d = rows[keep], cols[keep], d[keep]
    keep = ~csr_contains(not_negative, rows, cols)  # temporal zone and known positives are not candidates
    rows, cols, d = rows[keep], cols[keep], d[keep]
    src, dst = np.minimum(rows, cols), np.maximum(rows, cols)
    code = src * n + dst
    if exclude_codes is not None and len(exclude_codes):
        keep = ~np.isin(code, exclude_codes)
        src, dst, d, rows, code = src[keep], dst[keep], d[keep], rows[keep], code[keep]
    # cap per query frame, nearest first (rows are grouped and distance-sorted already)
    rank = np.zeros(len(rows), dtype=np.int64)
    if len(rows):
        starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
        rank = np.arange(len(rows)) - np.repeat(starts, np.diff(np.r_[starts, len(rows)]))
    keep = rank < max_per_frame
    src, dst, d, code = src[keep], dst[keep], d[keep], code[keep]
    order = np.lexsort((d, code))
    code, src, dst, d = code[order], src[order], dst[order], d[order]
    first = np.r_[True, code[1:] != code[:-1]] if len(code) else np.zeros(0, dtype=bool)
    return {"src": src[first], "dst": dst[first], "feature_distance": d[first].astype(np.float32), "tau": tau}


PROPOSED_BY = ("learned", "training_free", "both")


def top_k_pairs(descriptors, not_negative: CSR, k: int, exclude_codes: np.ndarray | None = None,
                exact_max_frames: int = 50_000, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest neighbours of every frame outside the temporal zone and the known positives (no
    threshold), as undirected pairs src < dst, unique, and not in `exclude_codes` (src * N + dst, decided)."""
    n = len(descriptors)
    # a frame's nearest neighbours are mostly its temporal ones: search past the widest exclusion row, then
    # keep the first k outside it
    zone = int(np.diff(not_negative[0]).max()) if n else 0
    idx, dist = knn(descriptors, min(k + zone, max(n - 1, 1)), exact_max_frames, chunk)
    rows = np.repeat(np.arange(n, dtype=np.int64), idx.shape[1])
    cols = idx.ravel()
    keep = (cols >= 0) & np.isfinite(dist.ravel())
    keep[keep] = ~csr_contains(not_negative, rows[keep], cols[keep])
    rank = np.cumsum(keep.reshape(n, -1), axis=1).ravel()  # 1-based rank among the kept of each row
    keep &= rank <= k
    rows, cols = rows[keep], cols[keep]
    src, dst = np.minimum(rows, cols), np.maximum(rows, cols)
    code = np.unique(src * n + dst)
    if exclude_codes is not None and len(exclude_codes):
        code = code[~np.isin(code, exclude_codes)]
    return code // n, code % n


def union_pairs(n: int, first: tuple[np.ndarray, np.ndarray], second: tuple[np.ndarray, np.ndarray],
                names: tuple[str, str] = ("learned", "training_free")) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Deduplicated union of two pair lists (src < dst): (src, dst, proposed_by) with proposed_by one of the
    two names or "both", sorted by src * n + dst."""
    a = np.asarray(first[0], np.int64) * n + np.asarray(first[1], np.int64)
    b = np.asarray(second[0], np.int64) * n + np.asarray(second[1], np.int64)
    code = np.union1d(a, b)
    in_a, in_b = np.isin(code, a), np.isin(code, b)
    label = np.where(in_a & in_b, "both", np.where(in_a, names[0], names[1])).astype(object)
    return code // n, code % n, label
