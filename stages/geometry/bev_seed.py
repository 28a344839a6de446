"""A MapClosures-style initial pose for a LiDAR pair: BEV density images, ORB features, 2D RANSAC.

Gupta et al. (ICRA 2024, "Effectively Detecting Loop Closures using Point Cloud Density Maps") rasterise a
local map into a bird's-eye density image (points per cell, min-max normalised, faint cells cleared),
detect ORB features on it and align two images by RANSAC over 2D rigid motions from two-point samples;
the inlier count judges the closure and the motion seeds the registration. Scan Context seeds (icp.py)
give a heading only; this seed also gives the translation, so ICP starts near the answer when the
revisit is several metres to the side.

Measured against the Scan Context seeds by bench/bench_lidar_checks.py (README): on the simulated drives
it added nothing to them at 1.5-1.8x the cost and did worse alone, so verify does not use it.

Pure functions of plain arrays (points in each frame's own coordinates).
"""
from __future__ import annotations

import math

import numpy as np

DENSITY_THRESHOLD = 0.05  # cells below this share of the densest cell are cleared (MapClosures' default)
ORB_FEATURES = 500
ORB_FAST_THRESHOLD = 35
MAX_HAMMING = 50  # bits; farther descriptor matches are dropped
RANSAC_INLIER_CELLS = 3.0  # a match is an inlier within this many cells of where the motion puts it
RANSAC_TRIALS = math.ceil(math.log(1 - 0.999) / math.log(1 - 0.1 ** 2))  # 10 % inliers, 99.9 % success


def density_image(xyz: np.ndarray, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 image whose rows are x cells and columns y cells, the (x, y) cell of its pixel (0, 0))."""
    cells = np.floor(np.asarray(xyz, np.float64)[:, :2] / resolution).astype(np.int64)
    if len(cells) == 0:
        return np.zeros((1, 1), np.uint8), np.zeros(2, np.int64)
    lower = cells.min(axis=0)
    cells -= lower
    shape = cells.max(axis=0) + 1
    counts = np.zeros(shape, np.float64)
    np.add.at(counts, (cells[:, 0], cells[:, 1]), 1.0)
    occupied = counts > 0
    low, high = counts[occupied].min(), counts[occupied].max()
    density = np.where(occupied, (counts - low) / max(high - low, 1e-12), 0.0)
    density[density <= DENSITY_THRESHOLD] = 0.0
    return (255 * density).astype(np.uint8), lower


def orb_features(image: np.ndarray, lower: np.ndarray, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) keypoint positions in metres (x, y of the cloud's frame), (K, 32) ORB descriptors."""
    import cv2

    orb = cv2.ORB_create(nfeatures=ORB_FEATURES, scaleFactor=1.2, nlevels=1, edgeThreshold=31,
                         fastThreshold=ORB_FAST_THRESHOLD)
    keypoints, descriptors = orb.detectAndCompute(np.ascontiguousarray(image), None)
    if descriptors is None or not keypoints:
        return np.zeros((0, 2)), np.zeros((0, 32), np.uint8)
    # a keypoint's pt is (column, row) = (y cell, x cell)
    rows_cols = np.array([(kp.pt[1], kp.pt[0]) for kp in keypoints], np.float64)
    return (rows_cols + lower + 0.5) * resolution, descriptors


def _kabsch_2d(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched 2D rigid fit: src, dst (T, K, 2) -> rotations (T, 2, 2), translations (T, 2), dst = R src + t."""
    ms, md = src.mean(axis=1, keepdims=True), dst.mean(axis=1, keepdims=True)
    cov = np.einsum("tki,tkj->tij", dst - md, src - ms)
    angle = np.arctan2(cov[:, 1, 0] - cov[:, 0, 1], cov[:, 0, 0] + cov[:, 1, 1])
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    translation = md[:, 0] - np.einsum("tij,tj->ti", rotation, ms[:, 0])
    return rotation, translation


def ransac_rigid_2d(src: np.ndarray, dst: np.ndarray, threshold: float, trials: int = RANSAC_TRIALS,
                    seed: int = 0) -> tuple[np.ndarray, int]:
    """(3x3 SE(2) mapping src points onto dst, inlier count) from matched points by two-point RANSAC,
    refitted on the inliers of the best trial. Fewer than two matches: the identity and 0."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if len(src) < 2:
        return np.eye(3), 0
    rng = np.random.default_rng(seed)
    first = rng.integers(0, len(src), trials)
    second = (first + rng.integers(1, len(src), trials)) % len(src)  # two different matches
    picks = np.stack([first, second], axis=1)
    rotation, translation = _kabsch_2d(src[picks], dst[picks])
    moved = np.einsum("tij,kj->tki", rotation, src) + translation[:, None, :]
    inliers = np.linalg.norm(moved - dst[None], axis=2) < threshold
    best = inliers[int(np.argmax(inliers.sum(axis=1)))]
    if best.sum() < 2:  # every sample degenerate (repeated points)
        return np.eye(3), 0
    rotation, translation = _kabsch_2d(src[best][None], dst[best][None])
    out = np.eye(3)
    out[:2, :2], out[:2, 2] = rotation[0], translation[0]
    return out, int(best.sum())


def bev_orb_seed(xyz_src: np.ndarray, xyz_dst: np.ndarray, resolution: float, seed: int = 0
                 ) -> tuple[np.ndarray, int]:
    """(4x4 planar motion mapping SRC points into DST's frame, RANSAC inliers) from the clouds' density images."""
    import cv2

    features = [orb_features(*density_image(xyz, resolution), resolution) for xyz in (xyz_src, xyz_dst)]
    (pts_src, desc_src), (pts_dst, desc_dst) = features
    transform = np.eye(4)
    if len(desc_src) < 2 or len(desc_dst) < 2:
        return transform, 0
    matches = [m for m in cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(desc_src, desc_dst)
               if m.distance <= MAX_HAMMING]
    if len(matches) < 2:
        return transform, 0
    src = pts_src[[m.queryIdx for m in matches]]
    dst = pts_dst[[m.trainIdx for m in matches]]
    planar, inliers = ransac_rigid_2d(src, dst, RANSAC_INLIER_CELLS * resolution, seed=seed)
    transform[:2, :2], transform[:2, 3] = planar[:2, :2], planar[:2, 2]
    return transform, inliers
