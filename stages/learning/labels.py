"""Label sets as compact CSR arrays (indptr, indices): no Python lists of lists, fine at N = 100k.

A labels folder holds three symmetric CSR sets and the log of decided pairs:
  temporal_*  frames within the temporal window n (fixed; used for tau_i and eps_i)
  pos_*       current positives P_i (temporal, later plus verified pairs)
  nonneg_*    frames that are NOT negatives of i (the k*n zone plus positives); everything else is a negative
  decisions.parquet   every verified pair, accepted or not, so no pair is checked twice
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

CSR = tuple[np.ndarray, np.ndarray]
SETS = ("temporal", "pos", "nonneg")

DECISIONS_SCHEMA = pa.schema([
    ("src", pa.int64()), ("dst", pa.int64()), ("accepted", pa.bool_()), ("score", pa.float32()),
    ("rmse", pa.float32()), ("inliers", pa.int32()), ("threshold", pa.float32()), ("yaw", pa.float32()),
    ("feature_distance", pa.float32()), ("epoch", pa.int32()), ("reason", pa.string()),
    ("relative_pose", pa.list_(pa.float64(), 16)),
    ("proposed_by", pa.string()),  # learned | training_free | both | propagated (expand.sources)
    ("parallax", pa.float32()),  # panoramas: the inliers' rotation-compensated parallax, radians (null otherwise)
])


def window_csr(runs: np.ndarray, radius: int) -> CSR:
    """Frames j != i of the same run with |i - j| <= radius, sorted; vectorised over offsets."""
    n = len(runs)
    offsets = np.concatenate([np.arange(-radius, 0), np.arange(1, radius + 1)]).astype(np.int64)
    cand = np.arange(n, dtype=np.int64)[:, None] + offsets[None, :]
    valid = (cand >= 0) & (cand < n)
    safe = np.clip(cand, 0, max(n - 1, 0))
    valid &= runs[safe] == runs[:, None]
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(valid.sum(axis=1), out=indptr[1:])
    return indptr, cand[valid]


def pairs_to_csr(n: int, src: np.ndarray, dst: np.ndarray) -> CSR:
    """Symmetric CSR from undirected pairs (duplicates and self pairs dropped)."""
    src = np.asarray(src, dtype=np.int64)
    dst = np.asarray(dst, dtype=np.int64)
    rows = np.concatenate([src, dst])
    cols = np.concatenate([dst, src])
    keep = rows != cols
    code = np.unique(rows[keep] * n + cols[keep])
    rows, cols = code // n, code % n
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    return indptr, cols


def csr_pairs(csr: CSR) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of every stored entry."""
    indptr, indices = csr
    rows = np.repeat(np.arange(len(indptr) - 1, dtype=np.int64), np.diff(indptr))
    return rows, indices


def csr_union(csr: CSR, src: np.ndarray, dst: np.ndarray) -> CSR:
    rows, cols = csr_pairs(csr)
    return pairs_to_csr(len(csr[0]) - 1, np.concatenate([rows, src]), np.concatenate([cols, dst]))


def csr_contains(csr: CSR, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Vectorised membership test of (row, col) entries (indices sorted per row)."""
    indptr, indices = csr
    n = len(indptr) - 1
    code = np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr)) * n + indices
    query = np.asarray(rows, dtype=np.int64) * n + np.asarray(cols, dtype=np.int64)
    pos = np.searchsorted(code, query)
    pos = np.clip(pos, 0, max(len(code) - 1, 0))
    return (code[pos] == query) if len(code) else np.zeros(len(query), dtype=bool)


def csr_minus(csr: CSR, other: CSR) -> CSR:
    """The entries of csr that other does not hold (e.g. the verified positives: pos less temporal)."""
    rows, cols = csr_pairs(csr)
    keep = ~csr_contains(other, rows, cols)
    indptr = np.zeros(len(csr[0]), dtype=np.int64)
    np.cumsum(np.bincount(rows[keep], minlength=len(csr[0]) - 1), out=indptr[1:])
    return indptr, cols[keep]


def csr_join(first: CSR, second: CSR) -> CSR:
    """The union of two CSR sets over the same frames."""
    rows, cols = csr_pairs(second)
    return csr_union(first, rows, cols)


def around_positives(pos: CSR, temporal: CSR) -> CSR:
    """For each frame i: its positives and every frame within the temporal window of one of them, i itself
    left out; symmetric (j near a positive of i puts i in j's row too: a pair serves both ways). Those show the
    place i is known to show, labelled or not, so none may serve as i's negative."""
    from scipy.sparse import csr_matrix, identity

    n = len(pos[0]) - 1
    def matrix(csr: CSR):
        return csr_matrix((np.ones(len(csr[1]), np.float32), csr[1], csr[0]), shape=(n, n))

    reach = (matrix(pos) @ (matrix(temporal) + identity(n, np.float32, format="csr"))).tocoo()
    keep = reach.row != reach.col
    return pairs_to_csr(n, reach.row[keep].astype(np.int64), reach.col[keep].astype(np.int64))


def radius_csr(positions: np.ndarray, radius: float) -> CSR:
    """Frames within `radius` metres (self excluded), from a KD-tree: never an N x N matrix."""
    from scipy.spatial import cKDTree

    tree = cKDTree(positions)
    pairs = tree.query_pairs(radius, output_type="ndarray")
    return pairs_to_csr(len(positions), pairs[:, 0], pairs[:, 1])


def save_labels(out: Path, sets: dict[str, CSR], decisions: pa.Table) -> None:
    for name in SETS:
        indptr, indices = sets[name]
        np.save(out / f"{name}_indptr.npy", indptr.astype(np.int64))
        np.save(out / f"{name}_indices.npy", indices.astype(np.int64))
    pq.write_table(decisions.cast(DECISIONS_SCHEMA), out / "decisions.parquet")


def load_labels(folder: Path) -> tuple[dict[str, CSR], pa.Table]:
    sets = {name: (np.load(folder / f"{name}_indptr.npy"), np.load(folder / f"{name}_indices.npy"))
            for name in SETS}
    return sets, pq.read_table(folder / "decisions.parquet")


def accepted_closures(decisions: pa.Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(src, dst, relative poses (K, 4, 4)) of the accepted decisions: the closures verified so far."""
    accepted = decisions.filter(pc.equal(decisions.column("accepted"), True))
    return (accepted.column("src").to_numpy().astype(np.int64), accepted.column("dst").to_numpy().astype(np.int64),
            np.array(accepted.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4))


def empty_decisions() -> pa.Table:
    return DECISIONS_SCHEMA.empty_table()
