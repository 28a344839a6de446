"""Models fitted with RANSAC on spherical bearings: the planar-motion essential matrix (2-point and seeded
1-point hypotheses, local optimisation), a free 5-DoF model (8-point), and the rotation-only model."""
from __future__ import annotations

import math

import numpy as np


ONE_POINT_SEEDS_PER_PEAK = 32  # seeded 1-point translation hypotheses per heading peak
RANSAC_CHUNK = 64  # 2-point samples scored at once (vectorised); adaptive stop checked after each chunk
RANSAC_CONFIDENCE = 0.999
LOOSE_FACTOR = 3.0  # inlier gate of local optimisation = this * threshold
ROTATION_THRESHOLD_FACTOR = 1.25  # a 2D error needs a wider gate than a 1D one for the same noise
ROTATION_ONLY_SHARE = 0.85  # rotation-only wins when it has >= this share of the essential inliers
GENERAL_MODEL_GAIN = 1.10  # the 5-DoF fit must explain this many times the planar inliers (+2) to be kept
GENERAL_RANSAC_BELOW_SHARE = 0.75  # 8-point RANSAC is run when the planar model explains fewer matches
GENERAL_MIN_INLIERS = 16  # twice the 8-point sample: fewer is what a free model fits to random matches



def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _exp_so3(omega: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(omega))
    if angle < 1e-12:
        return np.eye(3)
    k = omega / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


# ------------------------------------------------------------------------------------------------- models
def _cross(vector: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """vector (3,) x each row of rows (K,3); np.cross is slow for small arrays."""
    out = np.empty_like(rows)
    x, y, z = rows[:, 0], rows[:, 1], rows[:, 2]
    np.subtract(vector[1] * z, vector[2] * y, out=out[:, 0])
    np.subtract(vector[2] * x, vector[0] * z, out=out[:, 1])
    np.subtract(vector[0] * y, vector[1] * x, out=out[:, 2])
    return out


def _epipolar_parts(fa, fb, rotation, translation):
    """(residual, same side, rotated f_b, denominator) for E = [t]x R."""
    rotated_b = fb @ rotation.T
    normal_a = _cross(translation, rotated_b)  # = E f_b: the epipolar plane of f_b, seen in a
    normal_b = _cross(translation, fa)  # |E^T f_a| = |t x f_a|
    numerator = np.einsum("ij,ij->i", fa, normal_a)
    denominator = np.sqrt(0.5 * (np.einsum("ij,ij->i", normal_a, normal_a) + np.einsum("ij,ij->i", normal_b, normal_b)))
    denominator = np.maximum(denominator, 1e-9)
    same_side = np.einsum("ij,ij->i", normal_a, normal_b) > 0.0
    return numerator / denominator, same_side, rotated_b, denominator


def _epipolar_terms(fa, fb, rotation, translation):
    residuals, same_side, _, _ = _epipolar_parts(fa, fb, rotation, translation)
    return residuals, same_side


def epipolar_errors(fa: np.ndarray, fb: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Symmetric angular epipolar error (sine of the angle to the epipolar plane) of bearing matches.

    For E = [t]x R: |f_a^T E f_b| / rms(|E f_b|, |E^T f_a|). Matches on opposite sides of the baseline in
    their epipolar plane (impossible for a real point) get +inf.
    """
    residuals, same_side = _epipolar_terms(fa, fb, rotation, translation)
    return np.where(same_side, np.abs(residuals), np.inf)


def _rows_cross(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    lx, ly, lz = left[:, 0], left[:, 1], left[:, 2]
    rx, ry, rz = right[:, 0], right[:, 1], right[:, 2]
    return np.stack([ly * rz - lz * ry, lz * rx - lx * rz, lx * ry - ly * rx], axis=1)


def _translation_basis(translation: np.ndarray) -> np.ndarray:
    """(3,2) tangent basis at t: column 0 horizontal (z x t), column 1 = t x column 0 (vertical if t is)."""
    first = np.array([-translation[1], translation[0], 0.0])
    if np.linalg.norm(first) < 1e-9:  # vertical translation
        first = np.array([1.0, 0.0, 0.0])
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(translation, first)], axis=1)


PLANAR_PARAMETERS = [2, 3]  # yaw increment and horizontal turn of t: the planar model stays planar
GENERAL_PARAMETERS = [0, 1, 2, 3, 4]


def _refine_essential(fa, fb, rotation, translation, mask, parameters, iterations=6):
    """Levenberg-Marquardt on the epipolar residuals of the masked matches.

    Parameters: rotation increment w (R <- Exp(w) R) and a tangent step of t; `parameters` picks the free
    ones. The Jacobian is analytic with the residual denominators frozen per step (Sampson style):
    d num / d w = g x (f_a x t) and d num / d tau = B^T (g x f_a), with g = R f_b, num = f_a . (t x g).
    """
    fa_in, fb_in = fa[mask], fb[mask]
    fa_cross_t = -_cross(translation, fa_in)  # recomputed only when t changes
    residuals, _, rotated_b, denominator = _epipolar_parts(fa_in, fb_in, rotation, translation)
    cost = float(residuals @ residuals)
    damping = 1e-4
    for _ in range(iterations):
        basis = _translation_basis(translation)
        jacobian = np.concatenate(
            [_rows_cross(rotated_b, fa_cross_t), _rows_cross(rotated_b, fa_in) @ basis], axis=1
        )[:, parameters] / denominator[:, None]
        normal = jacobian.T @ jacobian
        gradient = jacobian.T @ residuals
        accepted = converged = False
        for _ in range(4):
            try:
                step = np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-12), -gradient)
            except np.linalg.LinAlgError:
                return rotation, translation
            full = np.zeros(5)
            full[parameters] = step
            new_rotation = _exp_so3(full[:3]) @ rotation
            new_translation = translation + basis @ full[3:]
            new_translation /= np.linalg.norm(new_translation)
            parts = _epipolar_parts(fa_in, fb_in, new_rotation, new_translation)
            new_cost = float(parts[0] @ parts[0])
            if new_cost < cost:
                converged = cost - new_cost < 1e-8 * cost or float(np.abs(step).max()) < 1e-8
                rotation, translation, cost = new_rotation, new_translation, new_cost
                residuals, _, rotated_b, denominator = parts
                fa_cross_t = -_cross(translation, fa_in)
                damping = max(damping * 0.3, 1e-9)
                accepted = True
                break
            damping *= 10.0
        if not accepted or converged:
            break
    return rotation, translation


def _local_optimisation(fa, fb, rotation, translation, sin_threshold, parameters, rounds=3):
    """Refit on the inliers (first on a loose gate), re-select inliers, repeat."""
    mask = epipolar_errors(fa, fb, rotation, translation) < sin_threshold * LOOSE_FACTOR
    for _ in range(rounds):
        if mask.sum() < len(parameters) + 1:
            break
        rotation, translation = _refine_essential(fa, fb, rotation, translation, mask, parameters)
        new_mask = epipolar_errors(fa, fb, rotation, translation) < sin_threshold
        if np.array_equal(new_mask, mask):
            break
        mask = new_mask
    return rotation, translation, mask


class _PlanarGeometry:
    """Per-match products reused by every planar hypothesis (E = [t]x Rz(theta), t = (tx, ty, 0))."""

    def __init__(self, fa: np.ndarray, fb: np.ndarray):
        xa, ya, za = fa.T
        xb, yb, zb = fb.T
        self.xa, self.ya, self.xb, self.yb = xa, ya, xb, yb
        # f_a^T E f_b = e1 xa zb + e2 ya zb + e3 za xb + e4 za yb with
        # e = (ty, -tx, -ty c + tx s, tx c + ty s) and the constraint e1^2 + e2^2 = e3^2 + e4^2.
        self.coefficients = np.stack([xa * zb, ya * zb, za * xb, za * yb], axis=1)
        self.za2, self.zb2 = za * za, zb * zb
        self.dot_p = xa * xb + ya * yb  # f_a . Rz f_b = c p + s q + z
        self.dot_q = ya * xb - xa * yb
        self.dot_z = za * zb

    def score(self, theta: np.ndarray, t_xy: np.ndarray, sin_threshold: float):
        """MSAC cost and inlier count of each hypothesis (theta (H,), t_xy (H,2) unit)."""
        c, s = np.cos(theta), np.sin(theta)
        tx, ty = t_xy[:, 0], t_xy[:, 1]
        e = np.stack([ty, -tx, -ty * c + tx * s, tx * c + ty * s])  # (4, H)
        numerator = self.coefficients @ e
        norm_a2 = self.zb2[:, None] + (self.xb[:, None] * e[2] + self.yb[:, None] * e[3]) ** 2
        norm_b2 = self.za2[:, None] + (self.xa[:, None] * e[0] + self.ya[:, None] * e[1]) ** 2
        err2 = numerator**2 / (0.5 * (norm_a2 + norm_b2) + 1e-18)
        # (t x f_a) . (t x R f_b) = (f_a . R f_b) - (t . f_a)(t . R f_b) must be > 0 (same side of baseline)
        a_dot_rb = self.dot_p[:, None] * c + self.dot_q[:, None] * s + self.dot_z[:, None]
        t_dot_a = self.xa[:, None] * tx + self.ya[:, None] * ty
        t_dot_rb = self.xb[:, None] * e[3] - self.yb[:, None] * e[2]
        err2 = np.where(a_dot_rb - t_dot_a * t_dot_rb > 0.0, err2, np.inf)
        thr2 = sin_threshold * sin_threshold
        return np.minimum(err2, thr2).sum(axis=0), (err2 < thr2).sum(axis=0)


def _two_point_planar_solutions(coefficient_pairs: np.ndarray):
    """Planar essential matrices through two matches each: (theta (H,), t_xy (H,2)), up to 2 per sample.

    Two linear equations in e (4 unknowns) leave a 2D null space e = cos(w) u + sin(w) v; the constraint
    e^T diag(1,1,-1,-1) e = 0 is A cos^2 + 2B cos sin + C sin^2 = 0, solved in closed form for w.
    """
    _, _, vh = np.linalg.svd(coefficient_pairs)  # (S,2,4) -> vh (S,4,4)
    u, v = vh[:, 2], vh[:, 3]
    q = np.array([1.0, 1.0, -1.0, -1.0])
    big_a = (u * u * q).sum(1)
    big_b = (u * v * q).sum(1)
    big_c = (v * v * q).sum(1)
    half_diff = 0.5 * (big_a - big_c)
    amplitude = np.hypot(half_diff, big_b)
    phase = np.arctan2(big_b, half_diff)
    # amplitude ~ 0: the whole null space satisfies the constraint (pure rotation); any w will do.
    cosine = np.clip(-0.5 * (big_a + big_c) / np.maximum(amplitude, 1e-300), -1.0, 1.0)
    real = (np.abs(-0.5 * (big_a + big_c)) <= amplitude * (1.0 + 1e-9)) | (amplitude < 1e-12)
    offset = np.arccos(cosine)
    omegas = np.concatenate([0.5 * (phase + offset), 0.5 * (phase - offset)])
    keep = np.concatenate([real, real])
    u2, v2 = np.concatenate([u, u]), np.concatenate([v, v])
    e = np.cos(omegas)[:, None] * u2 + np.sin(omegas)[:, None] * v2
    e = e[keep]
    return _planar_from_e(e)


def _planar_from_e(e: np.ndarray):
    t_xy = np.stack([-e[:, 1], e[:, 0]], axis=1)
    norm2 = (t_xy**2).sum(1)
    valid = norm2 > 1e-12
    e, t_xy, norm2 = e[valid], t_xy[valid], norm2[valid]
    tx, ty = t_xy[:, 0], t_xy[:, 1]
    cos_t = (tx * e[:, 3] - ty * e[:, 2]) / norm2
    sin_t = (tx * e[:, 2] + ty * e[:, 3]) / norm2
    theta = np.arctan2(sin_t, cos_t)
    return theta, t_xy / np.sqrt(norm2)[:, None]


def _one_point_planar_hypotheses(fa, fb, headings, rng, per_heading):
    """Given a heading, one match fixes the horizontal translation: t is orthogonal to Rz f_b x f_a and z."""
    thetas, translations = [], []
    for theta in headings:
        pick = rng.choice(len(fa), size=min(per_heading, len(fa)), replace=False)
        normals = np.cross(fb[pick] @ _rot_z(theta).T, fa[pick])
        t_xy = np.stack([normals[:, 1], -normals[:, 0]], axis=1)
        norm = np.linalg.norm(t_xy, axis=1)
        good = norm > 1e-6
        translations.append(t_xy[good] / norm[good, None])
        thetas.append(np.full(int(good.sum()), theta))
    if not thetas:
        return np.zeros(0), np.zeros((0, 2))
    return np.concatenate(thetas), np.concatenate(translations)


def _ransac_trials_needed(inlier_share: float, sample_size: int) -> float:
    """Samples after which an all-inlier sample was drawn with RANSAC_CONFIDENCE."""
    if inlier_share <= 0.0:
        return math.inf
    if inlier_share >= 1.0:
        return 0.0
    return math.log(1.0 - RANSAC_CONFIDENCE) / math.log(max(1.0 - inlier_share**sample_size, 1e-12))


def _fit_planar_essential(fa, fb, headings, sin_threshold, iterations, rng):
    """RANSAC over planar essential matrices, locally optimised: (rotation, translation, inlier mask) or None."""
    n = len(fa)
    geometry = _PlanarGeometry(fa, fb)
    best_cost, best_count, best = np.inf, -1, None

    def consider(theta, t_xy):
        nonlocal best_cost, best_count, best
        if len(theta) == 0:
            return
        cost, count = geometry.score(theta, t_xy, sin_threshold)
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best_cost, best_count, best = float(cost[k]), int(count[k]), (float(theta[k]), t_xy[k].copy())

    consider(*_one_point_planar_hypotheses(fa, fb, headings, rng, ONE_POINT_SEEDS_PER_PEAK))
    first = rng.integers(0, n, size=iterations)
    second = (first + 1 + rng.integers(0, n - 1, size=iterations)) % n
    done = 0
    while done < iterations:
        chunk = slice(done, min(done + RANSAC_CHUNK, iterations))
        pairs = np.stack([geometry.coefficients[first[chunk]], geometry.coefficients[second[chunk]]], axis=1)
        consider(*_two_point_planar_solutions(pairs))
        done = chunk.stop
        if done >= _ransac_trials_needed(max(best_count, 0) / n, sample_size=2):
            break
    if best is None:
        return None
    theta, t_xy = best
    return _local_optimisation(fa, fb, _rot_z(theta), np.array([t_xy[0], t_xy[1], 0.0]), sin_threshold,
                               PLANAR_PARAMETERS)


def _general_scores(fa, fb, rotations, translations, sin_threshold):
    """MSAC cost and inlier count of general hypotheses (rotations (H,3,3), unit translations (H,3))."""
    rotated_b = np.einsum("hij,mj->hmi", rotations, fb)  # (H,M,3)
    t = translations[:, None, :]
    normal_a = np.cross(t, rotated_b)
    normal_b = np.cross(t, fa[None, :, :])
    numerator = (normal_a * fa[None]).sum(-1)
    err2 = numerator**2 / (0.5 * ((normal_a**2).sum(-1) + (normal_b**2).sum(-1)) + 1e-18)
    err2 = np.where((normal_a * normal_b).sum(-1) > 0.0, err2, np.inf)
    thr2 = sin_threshold * sin_threshold
    return np.minimum(err2, thr2).sum(axis=1), (err2 < thr2).sum(axis=1)


def _eight_point_hypotheses(kron_rows: np.ndarray):
    """Essential matrices through 8 bearing matches each (linear), as (R, t) pairs (2 rotations per E)."""
    _, _, vh = np.linalg.svd(kron_rows)  # (S,8,9)
    essentials = vh[:, -1].reshape(-1, 3, 3)
    u, _, vt = np.linalg.svd(essentials)
    u = u * np.sign(np.linalg.det(u))[:, None, None]  # proper rotations (E is defined up to sign)
    vt = vt * np.sign(np.linalg.det(vt))[:, None, None]
    w = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rotations = np.concatenate([u @ w @ vt, u @ w.T @ vt])
    translations = np.concatenate([u[:, :, 2], u[:, :, 2]])
    return rotations, translations


def _fit_general_essential(fa, fb, sin_threshold, iterations, rng):
    """Free 5-DoF RANSAC (8-point on bearings): for tilted sensors or vertical motion."""
    n = len(fa)
    if n < GENERAL_MIN_INLIERS:  # the free model could not be kept anyway
        return None
    kron_ab = (fa[:, :, None] * fb[:, None, :]).reshape(n, 9)  # f_a^T E f_b = kron . vec(E)
    best_cost, best_count, best = np.inf, -1, None
    done = 0
    while done < iterations:
        size = min(RANSAC_CHUNK, iterations - done)
        samples = np.argpartition(rng.random((size, n)), 8, axis=1)[:, :8]
        rotations, translations = _eight_point_hypotheses(kron_ab[samples])
        cost, count = _general_scores(fa, fb, rotations, translations, sin_threshold)
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best_cost, best_count, best = float(cost[k]), int(count[k]), (rotations[k], translations[k])
        done += size
        if done >= _ransac_trials_needed(best_count / n, sample_size=8):
            break
    if best is None:
        return None
    return _local_optimisation(fa, fb, best[0], best[1], sin_threshold, GENERAL_PARAMETERS)


def _fit_essential(fa, fb, headings, sin_threshold, iterations, rng):
    """Planar essential model first; the free 5-DoF model when the planar one leaves clear evidence of
    misfit (many matches just outside its gate, or a low inlier share). The free model is kept only if it
    explains clearly more matches. Returns (rotation, translation, inlier mask, model name) or None."""
    planar = _fit_planar_essential(fa, fb, headings, sin_threshold, iterations, rng)
    if planar is None:
        return None
    rotation, translation, planar_mask = planar
    n_planar = int(planar_mask.sum())
    n_loose = int((epipolar_errors(fa, fb, rotation, translation) < sin_threshold * LOOSE_FACTOR).sum())
    candidates = []
    if n_loose >= GENERAL_MODEL_GAIN * n_planar + 2:
        candidates.append(_local_optimisation(fa, fb, rotation, translation, sin_threshold, GENERAL_PARAMETERS))
    if n_planar < GENERAL_RANSAC_BELOW_SHARE * len(fa):
        candidates.append(_fit_general_essential(fa, fb, sin_threshold, iterations, rng))
    candidates = [c for c in candidates if c is not None]
    if candidates:
        general = max(candidates, key=lambda c: int(c[2].sum()))
        n_general = int(general[2].sum())
        if n_general >= GENERAL_MODEL_GAIN * n_planar + 2 and n_general >= GENERAL_MIN_INLIERS:
            return general[0], general[1], general[2], "essential-general"
    return rotation, translation, planar_mask, "essential-planar"


def _rotation_errors(fa, fb, rotation):
    return np.linalg.norm(fa - fb @ rotation.T, axis=1)  # chord ~ angle for small errors


def _fit_rotation_only(fa, fb, headings, threshold):
    """Pure heading change seeded by the histogram peaks: yaw-only least squares, then free 3-DoF."""
    best = None
    for theta in headings:
        mask = _rotation_errors(fa, fb, _rot_z(theta)) < threshold * LOOSE_FACTOR
        for _ in range(3):
            if not mask.any():
                break
            fa_in, fb_in = fa[mask], fb[mask]
            dot_p = (fa_in[:, 0] * fb_in[:, 0] + fa_in[:, 1] * fb_in[:, 1]).sum()
            dot_q = (fa_in[:, 1] * fb_in[:, 0] - fa_in[:, 0] * fb_in[:, 1]).sum()
            theta = math.atan2(dot_q, dot_p)
            mask = _rotation_errors(fa, fb, _rot_z(theta)) < threshold
        count = int(mask.sum())
        if best is None or count > best[1]:
            best = (_rot_z(theta), count, mask)
    if best is None:
        return None
    rotation, count, mask = best
    free = rotation
    free_mask = mask
    for _ in range(2):  # Kabsch on the inliers: tolerates a tilted sensor
        if free_mask.sum() < 3:
            break
        u, _, vt = np.linalg.svd(fa[free_mask].T @ fb[free_mask])
        free = u @ np.diag([1.0, 1.0, 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0]) @ vt
        free_mask = _rotation_errors(fa, fb, free) < threshold
    if free_mask.sum() >= GENERAL_MODEL_GAIN * count + 2:
        return free, free_mask
    return rotation, mask
