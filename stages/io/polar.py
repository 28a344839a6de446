"""Polar image of a LiDAR or 2D laser scan: rings x sectors around the sensor (the network input of the
`polar` backbone, computed once per frame at ingest).

Sector k covers azimuths [k, k + 1) * 360 / sectors degrees counter-clockwise from the sensor's x axis, so a
turn of the sensor by a whole number of sectors is a circular shift of the columns. Rings are equal steps of
range between min_range and max_range (Scan Context's grid). Channels (POLAR_CHANNELS):
  0 occupancy: 1 where the cell holds a return;
  1 shape: 3D scans: the highest return above the scan's lowest (1st percentile of z), / 5 m;
           2D scans: where in the ring the returns lie, the mean of (range - ring start) / ring width;
  2 density: log(1 + returns in the cell) / log(1 + 64);
  3 intensity: the mean intensity in the cell (0 when the scan has none).
"""
from __future__ import annotations

import numpy as np

POLAR_CHANNELS = 4
HEIGHT_SCALE_M = 5.0
PLANAR_Z_TOL = 1e-6


def polar_image(points, rings: int, sectors: int, min_range: float, max_range: float) -> np.ndarray:
    """(POLAR_CHANNELS, rings, sectors) float32 polar image of a cloud (M, 3) or (M, 4) with intensity."""
    if rings < 1 or sectors < 1 or not 0 <= min_range < max_range:
        raise ValueError("need rings >= 1, sectors >= 1 and 0 <= min_range < max_range")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (M, 3) or (M, 4), got shape {pts.shape}")
    pts = pts[np.isfinite(pts).all(axis=1)]
    out = np.zeros((POLAR_CHANNELS, rings, sectors), dtype=np.float32)
    r = np.hypot(pts[:, 0], pts[:, 1])
    inside = (r >= min_range) & (r < max_range)
    pts, r = pts[inside], r[inside]
    if len(pts) == 0:
        return out
    planar = bool(np.abs(pts[:, 2]).max() <= PLANAR_Z_TOL)
    width = (max_range - min_range) / rings
    ring_f = (r - min_range) / width
    ring = np.minimum(ring_f.astype(np.int64), rings - 1)
    azimuth = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2 * np.pi)
    sector = np.minimum((azimuth * (sectors / (2 * np.pi))).astype(np.int64), sectors - 1)
    cell = ring * sectors + sector
    size = rings * sectors
    count = np.bincount(cell, minlength=size)
    occupied = count > 0
    out[0].flat[:] = occupied
    if planar:
        offset = np.bincount(cell, weights=ring_f - ring, minlength=size)
        out[1].flat[:] = np.divide(offset, count, out=np.zeros(size), where=occupied)
    else:
        z = pts[:, 2] - np.percentile(pts[:, 2], 1.0)
        top = np.full(size, -np.inf)
        np.maximum.at(top, cell, z)
        out[1].flat[:] = np.where(occupied, np.clip(top, 0.0, None) / HEIGHT_SCALE_M, 0.0)
    out[2].flat[:] = np.log1p(count) / np.log1p(64.0)
    if pts.shape[1] >= 4:
        total = np.bincount(cell, weights=pts[:, 3], minlength=size)
        out[3].flat[:] = np.divide(total, count, out=np.zeros(size), where=occupied)
    return out

