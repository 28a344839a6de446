"""Closure propagation: a verified loop closure predicts the closures of the frames around it.

A revisit is a stretch of road, not one frame. When frames i and j are verified as one place, with the
relative pose Z = inv(X_i) @ X_j (the convention of edges.parquet), the odometry O (locally accurate over a
few metres) places the frames a around i and b around j in j's coordinates:
    inv(X_j) @ X_a = inv(Z) @ inv(O_i) @ O_a        inv(X_j) @ X_b = inv(O_j) @ O_b
For each a within `window` frames of i, the frame b within `window` frames of j whose predicted position is
nearest is proposed, when it is within `radius` metres; and the same from j's side (every b gets its nearest
a: the two visits need not have the same frame spacing). Verification decides, as for every candidate: this
only proposes the neighbours of a revisit that the descriptors missed (SeqSLAM's sequence prior, here with
metric odometry in place of a constant speed). Pure numpy on plain arrays.
"""
from __future__ import annotations

import numpy as np

from stages.geometry.se3 import invert_se3
from stages.learning.labels import csr_pairs

CHUNK_CLOSURES = 2048  # closures per vectorised block: K x (2w+1)^2 distances in memory at a time


def _around(frames: np.ndarray, offsets: np.ndarray, runs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, W) frames at the offsets from each frame, clipped, and whether each is real and of the same run."""
    n = len(runs)
    near = frames[:, None] + offsets[None, :]
    valid = (near >= 0) & (near < n)
    near = np.clip(near, 0, n - 1)
    return near, valid & (runs[near] == runs[frames][:, None])


def propagated_pairs(odometry: np.ndarray, runs: np.ndarray, src: np.ndarray, dst: np.ndarray,
                     relative: np.ndarray, window: int, radius: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(src, dst, predicted distance in metres, predicted relative pose (K, 4, 4), inv(X_src) @ X_dst) of the
    pairs the closures (src, dst, relative) predict, src < dst, deduplicated (the smallest prediction kept);
    the closures themselves are not repeated.

    odometry (N, 4, 4) sensor-to-world in any one frame's coordinates; runs (N,) the recording each frame
    belongs to (the odometry does not link runs); relative (K, 4, 4) with Z = inv(X_src) @ X_dst."""
    odometry = np.asarray(odometry, dtype=np.float64)
    runs = np.asarray(runs, dtype=np.int64)
    src, dst = np.asarray(src, dtype=np.int64), np.asarray(dst, dtype=np.int64)
    relative = np.asarray(relative, dtype=np.float64).reshape(-1, 4, 4)
    n = len(odometry)
    src, dst, relative = np.r_[src, dst], np.r_[dst, src], np.concatenate([relative, invert_se3(relative)])
    offsets = np.arange(-int(window), int(window) + 1, dtype=np.int64)
    codes, distances, predicted = [np.zeros(0, np.int64)], [np.zeros(0, np.float64)], [np.zeros((0, 4, 4))]
    for start in range(0, len(src), CHUNK_CLOSURES):
        block = slice(start, start + CHUNK_CLOSURES)
        i, j, Z = src[block], dst[block], relative[block]
        a, a_ok = _around(i, offsets, runs)
        b, b_ok = _around(j, offsets, runs)
        # poses in j's coordinates
        pose_a = (invert_se3(Z) @ invert_se3(odometry[i]))[:, None] @ odometry[a]
        pose_b = invert_se3(odometry[j])[:, None] @ odometry[b]
        at_a, at_b = pose_a[..., :3, 3], pose_b[..., :3, 3]
        gap = np.linalg.norm(at_a[:, :, None, :] - at_b[:, None, :, :], axis=-1)
        gap[~np.broadcast_to(b_ok[:, None, :], gap.shape)] = np.inf
        nearest = np.argmin(gap, axis=2)
        best = np.take_along_axis(gap, nearest[..., None], axis=2)[..., 0]
        partner = np.take_along_axis(b, nearest, axis=1)
        keep = a_ok & (best <= radius) & (a != partner)
        lo, hi = np.minimum(a, partner)[keep], np.maximum(a, partner)[keep]
        codes.append(lo * n + hi)
        distances.append(best[keep])
        a_to_b = invert_se3(pose_a[keep]) @ np.take_along_axis(pose_b, nearest[..., None, None], axis=1)[keep]
        flipped = (a > partner)[keep]  # the pair is stored as (partner, a): the inverse pose
        a_to_b[flipped] = invert_se3(a_to_b[flipped])
        predicted.append(a_to_b)
    code, distance, pose = np.concatenate(codes), np.concatenate(distances), np.concatenate(predicted)
    given = np.minimum(src, dst) * n + np.maximum(src, dst)
    order = np.lexsort((distance, code))  # per pair, the smallest predicted distance first
    code, distance, pose = code[order], distance[order], pose[order]
    first = np.r_[True, code[1:] != code[:-1]] if len(code) else np.zeros(0, dtype=bool)
    code, distance, pose = code[first], distance[first], pose[first]
    fresh = ~np.isin(code, given)
    return code[fresh] // n, code[fresh] % n, distance[fresh], pose[fresh]


def joined(positives: tuple[np.ndarray, np.ndarray], src: np.ndarray, dst: np.ndarray, reach: int) -> np.ndarray:
    """(K,) bool: src already has a positive within `reach` frames of dst and dst one within reach of src,
    in the symmetric CSR (indptr, indices sorted per row): that stretch of the revisit is known already."""
    n = len(positives[0]) - 1
    rows, cols = csr_pairs(positives)
    code = rows * n + cols

    def near(row: np.ndarray, col: np.ndarray) -> np.ndarray:
        lo = row * n + np.clip(col - reach, 0, n - 1)
        hi = row * n + np.clip(col + reach, 0, n - 1)
        return np.searchsorted(code, hi, side="right") > np.searchsorted(code, lo, side="left")

    src, dst = np.asarray(src, dtype=np.int64), np.asarray(dst, dtype=np.int64)
    return near(src, dst) & near(dst, src)
