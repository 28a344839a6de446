"""Verification settings from the data: measure a sequence's scans, derive voxel, radii and thresholds.

kiss-icp derives its voxel size from the sensor's range (max_range / 100) and its correspondence threshold
from the motion it sees; fixed metres (a 0.75 m voxel) suit a 64-beam street LiDAR and leave ~25 points of
an indoor 2D laser scan. Here the ranges are the 95th percentile of what the sensor actually returned
(robust to a few max-range readings), and the point counts are checked after downsampling.

Pure functions of plain arrays; the stages decide where the values go and that user-set keys win.
"""
from __future__ import annotations

import math

import numpy as np

from stages.io.frames import finite_xyz

PLANAR_Z_TOL = 1e-6  # a scan whose |z| never exceeds this is a 2D laser scan
SAMPLE_SCANS = 200  # scans measured (evenly spaced over the sequence)
VOXEL_PER_RANGE = 0.01  # kiss-icp: voxel = max_range / 100 (here the 95th-percentile range)
MIN_VOXEL, MAX_VOXEL = 0.03, 1.5  # metres
NORMAL_RADIUS_VOXELS = 4.0  # normals from neighbours within this many voxels
CORRESPONDENCE_VOXELS = 3.0  # ICP correspondence distance (kiss-icp: 3 sigma of its adaptive threshold)
MIN_POINTS_SHARE = 0.25  # a cloud with fewer than this share of a typical downsampled scan is rejected
MIN_POINTS_FLOOR, MIN_POINTS_CEIL = 10, 50
RANGE_MARGIN = 1.1  # network range normalisation = this x the 95th-percentile range




def voxel_count(xyz: np.ndarray, voxel: float) -> int:
    """Occupied voxels of a cloud (the points a voxel filter keeps)."""
    if len(xyz) == 0:
        return 0
    return int(len(np.unique(np.floor(xyz / voxel).astype(np.int64), axis=0)))


def measure_scans(scans, sample: int = SAMPLE_SCANS) -> dict:
    """Facts about a sequence's scans: ranges, points per scan, extent, planar (2D laser) or 3D.

    `scans` is a sequence of (M, 3+) arrays in the sensor frame (sensor at the origin). At most `sample`
    scans, evenly spaced, are measured, so the cost does not grow with the sequence."""
    n = len(scans)
    if n == 0:
        raise ValueError("no scans to measure")
    picks = np.unique(np.linspace(0, n - 1, min(n, sample)).round().astype(int))
    ranges, counts, extents, max_abs_z = [], [], [], 0.0
    for i in picks:
        xyz = finite_xyz(scans[int(i)])
        r = np.linalg.norm(xyz, axis=1)
        xyz, r = xyz[r > 0], r[r > 0]
        counts.append(len(xyz))
        if len(xyz):
            ranges.append(r)
            extents.append(float(np.ptp(xyz[:, :2], axis=0).max()))
            max_abs_z = max(max_abs_z, float(np.abs(xyz[:, 2]).max()))
    if not ranges:
        raise ValueError("every measured scan is empty")
    r = np.concatenate(ranges)
    return {"scans_measured": int(len(picks)), "median_range": float(np.median(r)),
            "p95_range": float(np.percentile(r, 95)), "max_range": float(r.max()),
            "points_per_scan": float(np.median(counts)), "extent": float(np.median(extents)),
            "planar": bool(max_abs_z <= PLANAR_Z_TOL)}


def derive_settings(measured: dict, scans=None, voxel: float | None = None) -> dict:
    """Verification settings from measure_scans' facts.

    voxel = clip(p95_range / 100, 0.03, 1.5) m (kiss-icp's rule on a robust range); normal radius = 4 voxels;
    ICP correspondence distance = 3 voxels; min points = 25 % of a typical downsampled scan, 10..50
    (with `scans` given the downsampled count is measured, else estimated from the points per scan);
    network range normalisation = 1.1 x p95 range. Planar scans also get the correlative matcher's grid:
    resolution = voxel, likelihood sigma = 1.5 voxels, reach (query points used) = p95 range.
    A `voxel` given (a user's setting) replaces the derived one; the rest follow from it."""
    if voxel is None or voxel <= 0:
        voxel = float(np.clip(VOXEL_PER_RANGE * measured["p95_range"], MIN_VOXEL, MAX_VOXEL))
    if scans is not None and len(scans):
        picks = np.unique(np.linspace(0, len(scans) - 1, min(len(scans), 50)).round().astype(int))
        kept = float(np.median([voxel_count(finite_xyz(scans[int(i)]), voxel) for i in picks]))
    else:
        kept = measured["points_per_scan"]
    min_points = int(np.clip(math.floor(MIN_POINTS_SHARE * kept), MIN_POINTS_FLOOR, MIN_POINTS_CEIL))
    out = {"voxel": round(voxel, 4), "normal_radius": round(NORMAL_RADIUS_VOXELS * voxel, 4),
           "max_correspondence": round(CORRESPONDENCE_VOXELS * voxel, 4), "min_points": min_points,
           "network_max_range": round(RANGE_MARGIN * measured["p95_range"], 2),
           "points_after_voxel": kept, "planar": measured["planar"]}
    if measured["planar"]:
        out.update(grid_resolution=round(voxel, 4), likelihood_sigma=round(1.5 * voxel, 4),
                   reach=round(measured["p95_range"], 2))
    return out
