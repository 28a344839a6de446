"""Panorama keypoints and matching: ORB on the equirectangular image with a seam margin, pixel bearings,
ratio-test matching and the heading (roll) peaks of the matches' column differences."""
from __future__ import annotations

import math

import cv2
import numpy as np

from schemas.errors import DatasetError

# ORB pyramid parameters (OpenCV defaults); the seam margin below is derived from them.
ORB_SCALE_FACTOR = 1.2
ORB_LEVELS = 8
ORB_EDGE_THRESHOLD = 31
ORB_PATCH_SIZE = 31
ORB_FAST_THRESHOLD = 20
DESCRIPTOR_BYTES = 32

ROLL_BIN_DEG = 1.0  # column-difference histogram resolution
ROLL_PEAKS = 3  # heading seeds taken from the histogram (repeated structure can make the top peak wrong)
ROLL_PEAK_SEPARATION_DEG = 6.0

_EMPTY_XY = np.zeros((0, 2), np.float32)
_EMPTY_DESC = np.zeros((0, DESCRIPTOR_BYTES), np.uint8)


# --------------------------------------------------------------------------------------------- keypoints
def seam_margin() -> int:
    """Pixels of circular padding that give every ORB pyramid level full context across the seam."""
    return int(math.ceil(ORB_EDGE_THRESHOLD * ORB_SCALE_FACTOR ** (ORB_LEVELS - 1))) + 2


def panorama_keypoints(
    gray: np.ndarray, n_features: int = 1000, *, upright: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """ORB keypoints of an equirectangular panorama: ((M,2) float32 pixel (u, v), (M,32) uint8 descriptors).

    The image is padded circularly left/right (the panorama wraps) and by reflection top/bottom, so
    features on the seam and near the top/bottom rows are found; keypoints detected in the padding are
    copies of ones in the image and are dropped. `upright` computes descriptors at angle 0: yaw and planar
    motion do not rotate image patches, and upright BRIEF is more distinctive. An RGB (h,w,3) image is
    converted to gray. Too small or featureless images give empty arrays, never None.
    """
    image = np.asarray(gray)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY)
    if image.ndim != 2:
        raise DatasetError(f"expected a (h, w) gray or (h, w, 3) RGB image, got shape {image.shape}",
                           where="panorama image")
    if image.dtype != np.uint8:
        raise DatasetError(f"expected uint8 pixels, got {image.dtype}", where="panorama image")
    height, width = image.shape
    if n_features <= 0 or height < 8 or width < 8:
        return _EMPTY_XY.copy(), _EMPTY_DESC.copy()

    margin = seam_margin()
    padded = np.pad(image, ((0, 0), (margin, margin)), mode="wrap")
    padded = np.ascontiguousarray(np.pad(padded, ((margin, margin), (0, 0)), mode="symmetric"))
    # ORB spreads its budget over the whole padded area; ask for more so ~n_features land in the image.
    area_ratio = padded.size / image.size
    orb = cv2.ORB_create(
        nfeatures=int(math.ceil(n_features * area_ratio)), scaleFactor=ORB_SCALE_FACTOR,
        nlevels=ORB_LEVELS, edgeThreshold=ORB_EDGE_THRESHOLD, patchSize=ORB_PATCH_SIZE,
        fastThreshold=ORB_FAST_THRESHOLD,
    )
    keypoints = orb.detect(padded, None)
    if not keypoints:
        return _EMPTY_XY.copy(), _EMPTY_DESC.copy()
    pts = np.array([kp.pt for kp in keypoints], np.float64) - margin
    # Pixel centres are at integer coordinates; each image location appears exactly once in this range.
    inside = (pts[:, 0] >= -0.5) & (pts[:, 0] < width - 0.5) & (pts[:, 1] >= -0.5) & (pts[:, 1] < height - 0.5)
    kept = [keypoints[i] for i in np.flatnonzero(inside)]
    kept.sort(key=lambda kp: -kp.response)
    kept = kept[:n_features]
    if upright:
        for kp in kept:
            kp.angle = 0.0
    if not kept:
        return _EMPTY_XY.copy(), _EMPTY_DESC.copy()
    kept, descriptors = orb.compute(padded, kept)
    if descriptors is None or len(kept) == 0:
        return _EMPTY_XY.copy(), _EMPTY_DESC.copy()
    uv = np.array([kp.pt for kp in kept], np.float64) - margin
    uv[:, 0] = np.mod(uv[:, 0], width)
    return uv.astype(np.float32), np.ascontiguousarray(descriptors, dtype=np.uint8)


# ---------------------------------------------------------------------------------------------- geometry
def square_pixel_vertical_fov(width: int, height: int) -> float:
    """Vertical field of view of an equirectangular image with square pixels (2:1 -> pi), at most pi."""
    return min(math.pi, 2.0 * math.pi * height / width)


def pixel_to_bearing(uv: np.ndarray, width: int, height: int, vertical_fov: float = math.pi) -> np.ndarray:
    """Unit bearing vectors (M,3) in the sensor frame (x forward, y left, z up) of pixels (u, v).

    az = pi - 2 pi (u + 0.5) / W (u = W/2 looks forward, azimuth grows to the left);
    el = (0.5 - (v + 0.5) / H) * vertical_fov (top row looks up).
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    azimuth = math.pi - 2.0 * math.pi * (uv[:, 0] + 0.5) / width
    elevation = (0.5 - (uv[:, 1] + 0.5) / height) * vertical_fov
    cos_el = np.cos(elevation)
    return np.stack([cos_el * np.cos(azimuth), cos_el * np.sin(azimuth), np.sin(elevation)], axis=1)









def _wrap_angle(angle: float) -> float:
    wrapped = math.atan2(math.sin(angle), math.cos(angle))
    return math.pi if wrapped <= -math.pi + 1e-12 else wrapped


# ------------------------------------------------------------------------------------------------ matching
def match_descriptors(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours under Hamming distance that pass Lowe's ratio test: (idx_a, idx_b)."""
    empty = np.zeros(0, np.int64)
    if len(desc_a) < 2 or len(desc_b) < 2:
        return empty, empty.copy()
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
    idx_a, idx_b = [], []
    for pair in matcher.knnMatch(desc_a, desc_b, k=2):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            idx_a.append(pair[0].queryIdx)
            idx_b.append(pair[0].trainIdx)
    if not idx_a:
        return empty, empty.copy()
    idx_a, idx_b = np.asarray(idx_a, np.int64), np.asarray(idx_b, np.int64)
    # Mutual check, only for the b's that survived the ratio test (a fraction of the backward search).
    candidates_b = np.unique(idx_b)
    best_a_of_b = np.full(len(desc_b), -1, np.int64)
    for m in matcher.match(np.ascontiguousarray(desc_b[candidates_b]), desc_a):
        best_a_of_b[candidates_b[m.queryIdx]] = m.trainIdx
    mutual = best_a_of_b[idx_b] == idx_a
    return idx_a[mutual], idx_b[mutual]


def heading_peaks(u_a: np.ndarray, u_b: np.ndarray, width: int, n_peaks: int = ROLL_PEAKS) -> np.ndarray:
    """Candidate heading changes (rad, best first) from matched columns: peaks of a circular histogram.

    A heading change d moves image content by d*W/(2 pi) columns to the right, so u_b - u_a ~ d*W/(2 pi)
    for every distant point; parallax of near points spreads the votes but rarely moves the mode far.
    """
    if len(u_a) == 0:
        return np.zeros(0)
    shifts = np.mod((np.asarray(u_b, np.float64) - np.asarray(u_a, np.float64)) * (2.0 * math.pi / width),
                    2.0 * math.pi)
    n_bins = int(round(360.0 / ROLL_BIN_DEG))
    bin_width = 2.0 * math.pi / n_bins
    counts = np.bincount(np.minimum((shifts / bin_width).astype(np.int64), n_bins - 1), minlength=n_bins)
    kernel = np.array([1.0, 2.0, 3.0, 2.0, 1.0])
    smoothed = sum(w * np.roll(counts, k - 2) for k, w in enumerate(kernel))
    separation = max(1, int(round(ROLL_PEAK_SEPARATION_DEG / ROLL_BIN_DEG)))
    peaks = []
    order = np.argsort(-smoothed, kind="stable")
    for b in order:
        if smoothed[b] <= 0 or len(peaks) >= n_peaks:
            break
        if any(min(abs(b - p), n_bins - abs(b - p)) < separation for p in peaks):
            continue
        peaks.append(int(b))
    headings = []
    for b in peaks:
        centre = (b + 0.5) * bin_width
        near = np.abs(np.angle(np.exp(1j * (shifts - centre)))) <= 2.0 * bin_width
        mean = np.angle(np.exp(1j * shifts[near]).sum()) if near.any() else centre
        headings.append(_wrap_angle(float(mean)))
    return np.asarray(headings)
