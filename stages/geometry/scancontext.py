"""Scan Context (Kim & Kim, IROS 2018): a polar height grid of a LiDAR scan and its rotation search.

Conventions (shared by every function here):
- ring r covers ranges [r, r + 1) * max_range / rings around the sensor origin;
- sector s covers azimuths [-pi + s * w, -pi + (s + 1) * w), w = 2 pi / sectors, azimuth = atan2(y, x),
  so sectors go counter-clockwise starting behind the sensor;
- a *shift* s between a query grid A and a candidate grid B means np.roll(B, s, axis=1) ~ A: content at
  sector c of the candidate sits at sector c + s of the query. A point at azimuth az in the candidate
  frame is at az + s * w in the query frame, so the yaw mapping candidate points into the query frame
  (p_query = Rz(yaw) @ p_candidate) is +s * w (see shift_to_yaw).
"""
from __future__ import annotations

import functools

import numpy as np


def scan_context(points: np.ndarray, rings: int = 20, sectors: int = 60, max_range: float = 80.0) -> np.ndarray:
    """(rings, sectors) float32 grid; cell = max of (z - z_min + 1) over its points, 0 where empty.

    z_min is taken over all finite points of the cloud, so a flat 2D scan (z = 0) gives 1 for occupied
    cells. Points at or beyond max_range (horizontal range) and non-finite points fall in no cell; columns
    after the third (intensity) are ignored.
    """
    grid = np.zeros((rings, sectors), dtype=np.float32)
    xyz = np.asarray(points, dtype=np.float64)
    if xyz.size == 0:
        return grid
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise ValueError(f"points must be (M, 3) (extra columns such as intensity are ignored), got {xyz.shape}")
    xyz = xyz[:, :3]
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    if len(xyz) == 0:
        return grid
    z_min = xyz[:, 2].min()
    ranges = np.hypot(xyz[:, 0], xyz[:, 1])
    inside = ranges < max_range
    xyz, ranges = xyz[inside], ranges[inside]
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])  # [-pi, pi]
    ring = np.minimum((ranges * (rings / max_range)).astype(np.int64), rings - 1)
    # atan2 can return exactly +pi; that direction belongs to sector 0 (it equals -pi).
    sector = np.floor((azimuth + np.pi) * (sectors / (2.0 * np.pi))).astype(np.int64) % sectors
    height = (xyz[:, 2] - z_min + 1.0).astype(np.float32)
    np.maximum.at(grid.reshape(-1), ring * sectors + sector, height)
    return grid


def ring_key(sc: np.ndarray) -> np.ndarray:
    """Rotation-invariant (rings,) float32 key: the mean of each ring over its sectors."""
    return np.asarray(sc, dtype=np.float32).mean(axis=1)


@functools.lru_cache(maxsize=8)
def _diagonal_index(sectors: int) -> np.ndarray:
    # index[s, j] = column of the candidate that lands on query column j after a roll by s
    index = (np.arange(sectors)[None, :] - np.arange(sectors)[:, None]) % sectors
    index.setflags(write=False)
    return index


@functools.lru_cache(maxsize=8)
def _diagonal_flat_index(sectors: int) -> np.ndarray:
    # the same as a flat index into a (sectors, sectors) gram matrix: gram.ravel()[flat[s, j]] = gram[j, index[s, j]]
    flat = np.arange(sectors)[None, :] * sectors + _diagonal_index(sectors)
    flat.setflags(write=False)
    return flat


def scan_context_distances(sc_query: np.ndarray, sc_candidate: np.ndarray) -> np.ndarray:
    """Distance for every circular shift s (array of length sectors), as defined in scan_context_distance."""
    query = np.asarray(sc_query, dtype=np.float64)
    candidate = np.asarray(sc_candidate, dtype=np.float64)
    if query.shape != candidate.shape or query.ndim != 2:
        raise ValueError(f"scan contexts must share one (rings, sectors) shape: {query.shape}, {candidate.shape}")
    sectors = query.shape[1]
    norm_q = np.linalg.norm(query, axis=0)
    norm_c = np.linalg.norm(candidate, axis=0)
    unit_q = np.divide(query, norm_q, out=np.zeros_like(query), where=norm_q > 0)
    unit_c = np.divide(candidate, norm_c, out=np.zeros_like(candidate), where=norm_c > 0)
    # gram[j, k] = cosine between query column j and candidate column k; each shift is one wrapped diagonal.
    gram = unit_q.T @ unit_c
    # (flat gathers of the same elements in the same layout as gram[rows, cols]: the same sums, bit for bit)
    similarity = gram.ravel().take(_diagonal_flat_index(sectors)).sum(axis=1)
    # Kim & Kim average over the columns occupied in both scans (empty columns say nothing about the shape).
    pairs = ((norm_q > 0)[None, :] & (norm_c > 0).take(_diagonal_index(sectors))).sum(axis=1)
    return np.where(pairs > 0, 1.0 - similarity / np.maximum(pairs, 1), 1.0)


def scan_context_distance(sc_query: np.ndarray, sc_candidate: np.ndarray) -> tuple[float, int]:
    """(distance in [0, 2], best shift): min over circular column shifts of the mean column cosine distance.

    The shift s is the one for which np.roll(sc_candidate, s, axis=1) best matches sc_query. Two grids with
    no column occupied in both have distance 1.0 at every shift (shift 0 returned).
    """
    distances = scan_context_distances(sc_query, sc_candidate)
    best = int(np.argmin(distances))
    return float(distances[best]), best


def shift_to_yaw(shift: int, sectors: int) -> float:
    """Yaw (rad, in (-pi, pi]) of the rotation mapping candidate points into the query frame.

    With shift s from scan_context_distance(sc_query, sc_candidate): yaw = 2 pi s / sectors (wrapped), i.e.
    Rz(yaw) @ p_candidate is where that point appears in the query frame.
    """
    yaw = 2.0 * np.pi * (int(shift) % sectors) / sectors
    return float(yaw - 2.0 * np.pi) if yaw > np.pi else float(yaw)
