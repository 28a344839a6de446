"""Geometric verification of panorama pairs: ORB keypoints, heading (roll) estimate, bearing RANSAC.

A revisit can come from any heading, so nothing here assumes aligned images. The heading change is first
read off the matches' column differences (a circular histogram: under a pure yaw every match moves by the
same number of columns), then a geometric model is fitted with RANSAC on spherical bearings:

* a planar-motion essential matrix E = [t]x Rz(yaw), t horizontal (2-point minimal solver, plus 1-point
  hypotheses seeded with the roll estimate), locally optimised; when it leaves evidence of misfit, a free
  5-DoF (R, t) model (refined from it, and an 8-point RANSAC on bearings) that is kept only when it
  explains clearly more matches (tilted cameras, height changes);
* a rotation-only model (pure heading change, e.g. np.roll of the panorama), where E is degenerate.

The rotation-only model wins when it explains nearly as many matches as the essential one; then the
translation is not observable and is reported as zeros.

Errors are angles: the epipolar error of a match is the (symmetric) angle between a bearing and the
epipolar plane of its partner; the rotation error is the angle between a bearing and its rotated partner.
"""
from __future__ import annotations

import math

import numpy as np

from stages.geometry.essential import (ROTATION_ONLY_SHARE, ROTATION_THRESHOLD_FACTOR, _fit_essential,
                                       _fit_rotation_only)
from stages.geometry.orb import (DESCRIPTOR_BYTES, _wrap_angle, heading_peaks, match_descriptors, pixel_to_bearing,
                                 square_pixel_vertical_fov)

AZIMUTH_SECTORS = 16
MIN_INLIER_SECTORS = 3  # ok needs inliers spread over at least this many azimuth sectors
# Reasons that are a verdict, not a failure: the check ran and found the two images are not one place
# (a candidate of another street has few matches). Only the others (no keypoints) leave a pair unscorable.
VERDICTS = ("too few matches", "no model", "too few inliers", "inliers bunched in a narrow part of the view")


# ------------------------------------------------------------------------------------------ verification
def _result(ok, reason, inliers=0, matches=0, yaw=0.0, transform=None, model="none", roll_estimate=float("nan"),
            sectors=0, parallax=float("nan")):
    return {
        "ok": bool(ok),
        "reason": reason,
        "inliers": int(inliers),
        "inlier_ratio": float(inliers / matches) if matches else 0.0,
        "matches": int(matches),
        "yaw": float(yaw),
        "transform": np.eye(4) if transform is None else transform,
        "model": model,
        "roll_estimate": float(roll_estimate),
        "inlier_sectors": int(sectors),
        "parallax": float(parallax),
    }


def _check_side(xy, desc, name):
    xy = np.asarray(xy)
    desc = np.asarray(desc)
    if xy.ndim != 2 or xy.shape[1] != 2:
        return None, None, f"invalid input: {name} keypoints must be (M,2), got {xy.shape}"
    if desc.ndim != 2 or desc.shape[0] != xy.shape[0] or (desc.shape[0] and desc.shape[1] != DESCRIPTOR_BYTES):
        return None, None, f"invalid input: {name} descriptors must be ({xy.shape[0]},32), got {desc.shape}"
    if desc.dtype != np.uint8:
        return None, None, f"invalid input: {name} descriptors must be uint8, got {desc.dtype}"
    if not np.all(np.isfinite(xy)):
        return None, None, f"invalid input: {name} keypoints contain non-finite values"
    return xy.astype(np.float64), np.ascontiguousarray(desc), ""


def verify_panorama_pair(
    xy_a: np.ndarray, desc_a: np.ndarray, xy_b: np.ndarray, desc_b: np.ndarray, width: int, height: int, *,
    ratio: float = 0.8, ransac_threshold_deg: float = 1.0, ransac_iterations: int = 500,
    min_matches: int = 12, seed: int = 0, vertical_fov: float | None = None,
) -> dict:
    """Geometric check of two panoramas from their ORB keypoints (see panorama_keypoints).

    Returns a dict: ok, reason ("" when ok), inliers, inlier_ratio (inliers / matches), matches (mutual
    ratio-test matches), yaw (heading change mapping frame b into a, wrapped to (-pi, pi]), transform (4x4:
    rotation mapping b's bearings into a's frame, unit translation direction of b's origin in a, or zeros
    when the pair is explained by a pure rotation), model ("rotation", "essential-planar",
    "essential-general" or "none"), roll_estimate (heading from the column histogram alone) and
    inlier_sectors (of 16 azimuth sectors of a, those holding >= 2 inliers) and parallax (radians, see
    rotated_parallax; nan without a model). ok needs >= min_matches
    matches, >= min_matches inliers and inliers in >= 3 sectors. vertical_fov defaults to square pixels
    (2 pi H / W, at most pi). Deterministic for a seed; degenerate input never raises.
    """
    xa, da, problem = _check_side(xy_a, desc_a, "a")
    if not problem:
        xb, db, problem = _check_side(xy_b, desc_b, "b")
    if not problem and (int(width) <= 0 or int(height) <= 0):
        problem = f"invalid input: image size {width}x{height}"
    if problem:
        return _result(False, problem)
    if len(xa) == 0 or len(xb) == 0:
        return _result(False, "no keypoints")
    if len(xa) < 2 or len(xb) < 2:
        return _result(False, "too few keypoints")
    fov = square_pixel_vertical_fov(width, height) if vertical_fov is None else float(vertical_fov)

    idx_a, idx_b = match_descriptors(da, db, ratio)
    n_matches = len(idx_a)
    if n_matches < max(min_matches, 3):
        return _result(False, "too few matches", matches=n_matches)
    uv_a, uv_b = xa[idx_a], xb[idx_b]
    headings = heading_peaks(uv_a[:, 0], uv_b[:, 0], width)
    roll = float(headings[0])
    fa = pixel_to_bearing(uv_a, width, height, fov)
    fb = pixel_to_bearing(uv_b, width, height, fov)
    threshold = math.radians(ransac_threshold_deg)
    rng = np.random.default_rng(seed)

    rotation_fit = _fit_rotation_only(fa, fb, headings, 2.0 * math.sin(0.5 * threshold * ROTATION_THRESHOLD_FACTOR))
    essential_fit = _fit_essential(fa, fb, headings, math.sin(threshold), max(int(ransac_iterations), 1), rng)

    n_rotation = int(rotation_fit[1].sum()) if rotation_fit is not None else 0
    n_essential = int(essential_fit[2].sum()) if essential_fit is not None else 0
    transform = np.eye(4)
    if rotation_fit is not None and (essential_fit is None or n_rotation >= ROTATION_ONLY_SHARE * n_essential):
        transform[:3, :3] = rotation_fit[0]
        transform[:3, 3] = 0.0
        n_inliers, model, mask = n_rotation, "rotation", rotation_fit[1]
    elif essential_fit is not None:
        rotation, translation, mask, model = essential_fit
        # Sign of t: a point seen from b (at t) lies further from the direction of t than seen from a.
        rotated_b = fb[mask] @ rotation.T
        ahead = np.sign(fa[mask] @ translation - rotated_b @ translation)
        if ahead.sum() < 0:
            translation = -translation
        transform[:3, :3] = rotation
        transform[:3, 3] = translation
        n_inliers = n_essential
    else:
        return _result(False, "no model", matches=n_matches, roll_estimate=roll)
    yaw = _wrap_angle(math.atan2(transform[1, 0], transform[0, 0]))
    sectors = inlier_sectors(uv_a[mask, 0], width)
    if n_inliers < min_matches:
        reason = "too few inliers"
    elif sectors < MIN_INLIER_SECTORS:
        reason = "inliers bunched in a narrow part of the view"
    else:
        reason = ""
    return _result(not reason, reason, n_inliers, n_matches, yaw, transform, model, roll, sectors,
                   rotated_parallax(fa[mask], fb[mask], transform[:3, :3]))


def rotated_parallax(fa: np.ndarray, fb: np.ndarray, rotation: np.ndarray) -> float:
    """Mean angle (radians) between a's inlier bearings and b's, turned into a's frame: what is left of
    the motion once the heading change is taken out. It grows with the distance between the two views
    (as baseline / depth), so it measures how far apart they are in units the sequence itself sets:
    verify compares it with the parallax of each frame's temporal neighbours. The mean, not the median:
    the near points that move most are what tells a view 2 m away from one 5 m away."""
    if len(fa) == 0:
        return float("nan")
    cosines = np.clip(np.einsum("ij,ij->i", fa, fb @ np.asarray(rotation).T), -1.0, 1.0)
    return float(np.arccos(cosines).mean())


def inlier_sectors(u: np.ndarray, width: int) -> int:
    """Azimuth sectors (of AZIMUTH_SECTORS) holding at least 2 inliers: one repeated texture patch
    (a tiled wall, a row of windows) can give many consistent matches, but only in one or two sectors."""
    sector = np.minimum((np.mod(np.asarray(u, np.float64), width) * AZIMUTH_SECTORS / width).astype(np.int64),
                        AZIMUTH_SECTORS - 1)
    return int((np.bincount(sector, minlength=AZIMUTH_SECTORS) >= 2).sum())
