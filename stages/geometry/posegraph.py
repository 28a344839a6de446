"""Odometry and a robust pose graph: which verified loop closures agree with the motion between them.

Pure algorithms on plain arrays (numpy + GTSAM); no config object, no files.

- chain_odometry: a trajectory from registrations of nearby frames (i -> i+1 first, i -> i+2.. when that
  one failed), in the first frame's coordinates.
- pairwise_consistency + max_clique: PCM (Mangelson et al., "Pairwise Consistent Measurement Set
  Maximization for Robust Multi-robot Map Merging", ICRA 2018). Closure c between frames i and j implies a
  world-frame correction W_c = X_i Z_c X_j^-1 of the odometry X; two closures agree when their
  corrections agree up to the odometry drift accumulated between them (a chi-square test on the loop
  X_j^-1 W_a^-1 W_b X_j). The largest mutually consistent set is kept.
- optimise: GTSAM pose graph (Pose2 for planar motion, Pose3 for 6-DoF) of the odometry steps (known
  inliers) and the closures, solved with graduated non-convexity (GncLMOptimizer, truncated least squares;
  Yang et al., RA-L 2020). Closures whose final GNC weight is below 0.5 are outliers.
- check_closures: the whole check: PCM (optional) then GNC over what PCM kept.

Poses are 4x4 sensor-to-world; a closure (i, j, Z) has Z = inv(X_i) @ X_j (maps j's points into i's frame),
the convention of edges.parquet. Rotation-only closures (panoramas: no metric translation) constrain the
heading only; their translation is ignored by both tests.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from stages.geometry.link_reasons import STEP_BRIDGED, STEP_PREDICTED
from stages.geometry.se3 import invert_se3

METHODS = ("pcm+gnc", "gnc", "pcm", "none")
# Levenberg-Marquardt iterations inside each GNC step (GTSAM's default 100): the same verdicts and poses on
# the CARMEN freiburg campus log (2,008 poses, 756 closures) in a third of the time.
LM_ITERATIONS = 20
# frames added per iSAM2 update when the graph is solved in time order (_chronological): one estimate of the
# batch's last frame per update, not of every frame
CHRONOLOGICAL_BATCH = 50
# GNC's control parameter mu grows by this factor per step (GTSAM's default 1.4): the same verdicts on twelve
# finished runs (CARMEN logs, KITTI, simulated towns; bench/bench_consistency_speed.py) in 50-70 % of the time
# where it takes over a second (a 4,000-frame town, 24,000 closures: 28 GNC steps at 1.4, 24.1 -> 16.5 s)
GNC_MU_STEP = 2.0


@dataclass(frozen=True)
class Noise:
    """Standard deviations: odometry per step between consecutive frames, closures per measurement."""
    odom_t: float = 0.05  # metres per step
    odom_r: float = 0.01  # radians per step
    closure_t: float = 0.2  # metres
    closure_r: float = 0.05  # radians
    odom_bias_r: float = 0.002  # radians per step of systematic heading drift PCM allows for (grows with steps^2)


# Odometry steps of a planar graph that no registration measured (a gap: the chain repeats the pose) get this
# loose prior instead of none: metres and radians. From the CARMEN runs' caches (consistency rerun, README):
# ATE csail 2.76 -> 0.85 m, freiburg-campus 7.37 -> 4.51 m, fhw 0.28 m either way; 3D LiDAR keeps a free step.
PLANAR_GAP_SIGMA_T = 3.0
PLANAR_GAP_SIGMA_R = 0.7
# Steps that a constant-velocity model predicted (verify.link_predict_min_fit, paircheck2d.predict_links) are a
# guess, not a measurement: about a step's deviation from the neighbours' in translation and, since outdoors the
# matcher's rotation on such links was up to 16 degrees off (freiburg-campus, README: predicted links), 20
# degrees in rotation. Far below a flip: closures on the two sides of a guess turned end for end disagree.
PREDICTED_STEP_SIGMA_T = 0.5
PREDICTED_STEP_SIGMA_R = 0.35
# Steps bridged at constant velocity over a failed link (verify.link_bridge, paircheck2d.bridge_links): the robot
# moved about a step (freiburg-campus' 60 bridges: 0.24 m median, 1.24 m at most off the corrected poses), but
# nothing measured its turn, and a robot that turns on the spot turns 90-180 degrees in one step: the heading
# is as open as a gap's.
BRIDGED_STEP_SIGMA_T = PREDICTED_STEP_SIGMA_T
BRIDGED_STEP_SIGMA_R = PLANAR_GAP_SIGMA_R
# a guessed step's (metres, radians) by its kind (link_reasons.step_kinds, odometry.predicted_steps)
GUESS_SIGMAS = {STEP_PREDICTED: (PREDICTED_STEP_SIGMA_T, PREDICTED_STEP_SIGMA_R),
                STEP_BRIDGED: (BRIDGED_STEP_SIGMA_T, BRIDGED_STEP_SIGMA_R)}


def guess_sigmas(kinds: np.ndarray, measured_t: float, measured_r: float) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_t, sigma_r), each like kinds: a step's noise by its kind (STEP_*), measured ones at the given."""
    kinds = np.asarray(kinds, dtype=np.int64)
    sigma_t = np.choose(kinds, [measured_t, *(GUESS_SIGMAS[k][0] for k in (STEP_PREDICTED, STEP_BRIDGED))])
    sigma_r = np.choose(kinds, [measured_r, *(GUESS_SIGMAS[k][1] for k in (STEP_PREDICTED, STEP_BRIDGED))])
    return np.asarray(sigma_t, dtype=np.float64), np.asarray(sigma_r, dtype=np.float64)


def noise_from(cfg: dict) -> Noise:
    """Noise from the consistency config section's sigma keys."""
    return Noise(odom_t=cfg["odom_sigma_t"], odom_r=cfg["odom_sigma_r"], closure_t=cfg["closure_sigma_t"],
                 closure_r=cfg["closure_sigma_r"], odom_bias_r=cfg["odom_bias_r"])


@dataclass
class ConsistencyResult:
    consistent: np.ndarray  # (K,) bool, per closure
    poses: np.ndarray  # (N,4,4) optimised trajectory (the odometry when there is nothing to optimise)
    pcm_kept: np.ndarray  # (K,) bool: in the largest pairwise-consistent set (all True without PCM)
    gnc_weight: np.ndarray  # (K,) float: final GNC weight (nan for closures GNC did not see)
    unchecked: np.ndarray  # (K,) bool: a frame of the closure is alone in its odometry segment (never consistent)
    seconds: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
# small SE(3) helpers on (..., 4, 4) arrays


def _angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle of (..., 3, 3) rotation matrices, radians 0..pi."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def se2(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


def planarise(T: np.ndarray) -> np.ndarray:
    """The (x, y, yaw) part of (..., 4, 4) transforms as 4x4 (z, roll, pitch dropped)."""
    T = np.asarray(T, dtype=np.float64)
    yaw = np.arctan2(T[..., 1, 0], T[..., 0, 0])
    out = np.zeros(T.shape[:-2] + (4, 4))
    out[..., 0, 0] = out[..., 1, 1] = np.cos(yaw)
    out[..., 1, 0] = np.sin(yaw)
    out[..., 0, 1] = -np.sin(yaw)
    out[..., 2, 2] = out[..., 3, 3] = 1.0
    out[..., :2, 3] = T[..., :2, 3]
    return out


# --------------------------------------------------------------------------------------------------
# odometry


def chain_odometry(n: int, src: np.ndarray, dst: np.ndarray, relative: np.ndarray, ok: np.ndarray | None = None,
                   runs: np.ndarray | None = None, max_gap: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Trajectory (N,4,4) from registrations of nearby frames, and (N,) bool: frame i had no usable edge.

    Frame i is placed from the closest earlier frame j (i - max_gap <= j < i, same run) whose registration
    (j, i) succeeded: X_i = X_j @ T_ji. With none, it repeats X_{i-1} (a gap, flagged). Each run starts at
    the end of the previous one (the runs are not registered to each other; closures may join them).
    Edges may come in either orientation: (i, j) with i > j is inverted."""
    src = np.asarray(src, dtype=np.int64)
    dst = np.asarray(dst, dtype=np.int64)
    relative = np.asarray(relative, dtype=np.float64).reshape(-1, 4, 4)
    ok = np.ones(len(src), dtype=bool) if ok is None else np.asarray(ok, dtype=bool)
    flip = src > dst
    a, b = np.where(flip, dst, src), np.where(flip, src, dst)
    rel = relative.copy()
    rel[flip] = invert_se3(relative[flip])
    keep = ok & (a != b) & (b - a <= max_gap) & np.isfinite(rel).all(axis=(1, 2))
    runs = np.zeros(n, dtype=np.int64) if runs is None else np.asarray(runs)
    best: dict[int, tuple[int, np.ndarray]] = {}
    for j, i, T in zip(a[keep], b[keep], rel[keep]):
        if runs[j] != runs[i]:
            continue
        prev = best.get(int(i))
        if prev is None or j > prev[0]:
            best[int(i)] = (int(j), T)
    poses = np.empty((n, 4, 4))
    gap = np.zeros(n, dtype=bool)
    if n == 0:
        return poses, gap
    poses[0] = np.eye(4)
    for i in range(1, n):
        found = best.get(i)
        if found is not None and runs[i] == runs[i - 1]:
            poses[i] = poses[found[0]] @ found[1]
        else:
            poses[i] = poses[i - 1]
            gap[i] = runs[i] == runs[i - 1]
    return poses, gap


def relative_to_first(poses: np.ndarray) -> np.ndarray:
    """Poses expressed in the first frame's coordinates (X_0 = identity)."""
    poses = np.asarray(poses, dtype=np.float64)
    return invert_se3(poses[0])[None] @ poses if len(poses) else poses


# --------------------------------------------------------------------------------------------------
# PCM


def _path_length(poses: np.ndarray) -> np.ndarray:
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def pairwise_consistency(odometry: np.ndarray, src: np.ndarray, dst: np.ndarray, relative: np.ndarray,
                         noise: Noise, *, dof: int = 3, rotation_only: np.ndarray | None = None,
                         probability: float = 0.99, runs: np.ndarray | None = None,
                         guessed: np.ndarray | None = None, chunk: int = 256) -> np.ndarray:
    """(K,K) bool: closures a and b agree with each other and the odometry between them (diagonal True).

    The loop a -> odometry -> b -> odometry is tested with a chi-square test (`probability`, 2 or 3 degrees
    of freedom in the plane, 6 in 3D). Its covariance: both closures' noise plus the odometry drift over the
    steps between them (s steps: s * odom_t^2 in translation, s * odom_r^2 in rotation, and the rotation
    drift acting on the lever arm: s * odom_r^2 * L^2 with L the distance spanned; a systematic heading
    drift odom_bias_r adds (s * odom_bias_r)^2 to the rotation drift; guessed (N,) the kind of the step into
    each frame (STEP_*, bool: predicted), a guessed one counts at its guess_sigmas instead). Pairs whose
    frames lie in different runs cannot be tested (no odometry between them) and count as consistent."""
    from scipy.stats import chi2

    X = np.asarray(odometry, dtype=np.float64)
    src = np.asarray(src, dtype=np.int64)
    dst = np.asarray(dst, dtype=np.int64)
    Z = np.asarray(relative, dtype=np.float64).reshape(-1, 4, 4)
    k = len(src)
    rot_only = np.zeros(k, dtype=bool) if rotation_only is None else np.asarray(rotation_only, dtype=bool)
    runs = np.zeros(len(X), dtype=np.int64) if runs is None else np.asarray(runs)
    W = X[src] @ Z @ invert_se3(X[dst])  # world-frame correction each closure implies
    Wi = invert_se3(W)
    pj = X[dst, :3, 3]
    path = _path_length(X)
    kinds = np.zeros(len(X), dtype=np.int64) if guessed is None else np.asarray(guessed, dtype=np.int64)
    sigma_t, sigma_r = guess_sigmas(kinds, noise.odom_t, noise.odom_r)
    # the variance the guessed steps add over a measured one's, summed along the chain
    extra_t, extra_r = np.cumsum(sigma_t ** 2 - noise.odom_t ** 2), np.cumsum(sigma_r ** 2 - noise.odom_r ** 2)
    t_dims, r_dims = (2, 1) if dof == 3 else (3, 3)
    limit_full = chi2.ppf(probability, t_dims + r_dims)
    limit_rot = chi2.ppf(probability, r_dims)
    out = np.zeros((k, k), dtype=bool)
    for start in range(0, k, chunk):
        a = np.arange(start, min(start + chunk, k))
        # D = W_a^-1 W_b, then conjugated into frame j_a: the loop's error in a local frame
        R = np.einsum("aij,bjk->abik", Wi[a, :3, :3], W[:, :3, :3])
        t = np.einsum("aij,bj->abi", Wi[a, :3, :3], W[:, :3, 3]) + Wi[a, None, :3, 3]
        p = pj[a][:, None, :]
        err_world = np.einsum("abij,aj->abi", R, pj[a]) + t - p
        Rj = X[dst[a], :3, :3]
        err_t = np.einsum("aji,abj->abi", Rj, err_world)
        err_r = _angle(R)
        steps = (np.abs(src[a, None] - src[None, :]) + np.abs(dst[a, None] - dst[None, :])).astype(np.float64)
        lever = np.maximum(np.abs(path[src[a], None] - path[None, src]), np.abs(path[dst[a], None] - path[None, dst]))
        g_r = (np.abs(extra_r[src[a], None] - extra_r[None, src]) +
               np.abs(extra_r[dst[a], None] - extra_r[None, dst]))  # what the guessed steps among them add
        g_t = np.abs(extra_t[src[a], None] - extra_t[None, src]) + np.abs(extra_t[dst[a], None] - extra_t[None, dst])
        rot_drift = steps * noise.odom_r ** 2 + g_r + (steps * noise.odom_bias_r) ** 2
        var_r = 2 * noise.closure_r ** 2 + rot_drift
        var_t = 2 * noise.closure_t ** 2 + steps * noise.odom_t ** 2 + g_t + rot_drift * lever ** 2
        if dof == 3:
            err_t = err_t[..., :2]
        m_r = err_r ** 2 / var_r  # in 3D, angle^2 = the squared norm of the rotation vector
        m_full = m_r + (err_t ** 2).sum(-1) / var_t
        either_rot = rot_only[a, None] | rot_only[None, :]
        passed = np.where(either_rot, m_r <= limit_rot, m_full <= limit_full)
        crossed = (runs[src[a], None] != runs[None, src]) | (runs[dst[a], None] != runs[None, dst])
        out[a] = passed | crossed
    np.fill_diagonal(out, True)
    return out & out.T


def max_clique(adjacency: np.ndarray, seeds: int = 32) -> np.ndarray:
    """(K,) bool: a large clique of the symmetric boolean adjacency (greedy from many seeds).

    Exact maximum clique is NP-hard; PCM papers use heuristics for large sets too. From each of the
    `seeds` highest-degree vertices, repeatedly add the candidate with the most neighbours among the
    remaining candidates; keep the largest clique found. O(seeds * K^2)."""
    A = np.asarray(adjacency, dtype=bool)
    k = len(A)
    if k == 0:
        return np.zeros(0, dtype=bool)
    Af = A.astype(np.float32)
    degree = A.sum(1)
    best = np.zeros(k, dtype=bool)
    for seed in np.argsort(-degree, kind="stable")[:seeds]:
        if degree[seed] <= best.sum():
            break  # no clique through this seed can be larger
        clique = np.zeros(k, dtype=bool)
        clique[seed] = True
        cand = A[seed].copy()
        cand[seed] = False
        inner = Af[:, cand].sum(1)  # every vertex's neighbours among the candidates, kept up to date
        while cand.any():
            pick = int(np.argmax(np.where(cand, inner, -1.0)))
            clique[pick] = True
            removed = cand & ~A[pick]
            removed[pick] = True
            cand &= ~removed
            inner -= Af[:, removed].sum(1)
        if clique.sum() > best.sum():
            best = clique
    return best


# --------------------------------------------------------------------------------------------------
# GTSAM pose graph with GNC


def _gtsam_pose(T: np.ndarray, dof: int):
    import gtsam

    if dof == 3:
        return gtsam.Pose2(float(T[0, 3]), float(T[1, 3]), float(math.atan2(T[1, 0], T[0, 0])))
    return gtsam.Pose3(gtsam.Rot3(np.ascontiguousarray(T[:3, :3])), np.ascontiguousarray(T[:3, 3]))


def _matrix(pose, dof: int) -> np.ndarray:
    if dof == 3:
        return se2(pose.x(), pose.y(), pose.theta())
    return np.asarray(pose.matrix(), dtype=np.float64)


def _sigmas(t: float, r: float, dof: int) -> np.ndarray:
    return np.array([t, t, r]) if dof == 3 else np.array([r, r, r, t, t, t])  # Pose3 tangent: rotation first


def _chronological(graph, n: int, steps: np.ndarray, first, dof: int):
    """graph (frames 0..n-1) solved in time order with iSAM2: each factor enters with the later of its frames,
    and each new frame starts where the odometry step puts it from the estimate of the frame before, as a
    SLAM system builds its map. Solved at once from a chain that drifts by tens of metres, Levenberg-Marquardt
    can stop in a twisted local minimum (freiburg-campus: 32.3 m from the corrected poses at a graph error of
    14,811, against 2.84 m and 162 from the corrected poses or in time order, README)."""
    import gtsam

    params = gtsam.ISAM2Params()
    params.setFactorization("QR")  # Cholesky called the freshly added frames of long chains indeterminate
    isam = gtsam.ISAM2(params)
    by_frame = [[] for _ in range(n)]
    for f in range(graph.size()):
        by_frame[max(graph.at(f).keys())].append(f)
    at = "calculateEstimatePose2" if dof == 3 else "calculateEstimatePose3"
    last = first
    for start in range(0, n, CHRONOLOGICAL_BATCH):
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for i in range(start, min(start + CHRONOLOGICAL_BATCH, n)):
            last = last if i == 0 else last.compose(_gtsam_pose(steps[i - 1], dof))
            values.insert(i, last)
            for f in by_frame[i]:
                factors.add(graph.at(f))
        isam.update(factors, values)
        last = getattr(isam, at)(min(start + CHRONOLOGICAL_BATCH, n) - 1)
    return isam.calculateEstimate()


def _least_squares(graph, initial, steps: np.ndarray, dof: int, chronological: bool = True):
    """Levenberg-Marquardt from `initial` and (chronological) from the graph solved in time order
    (_chronological): the solution with the lower graph error."""
    import gtsam

    n = initial.size()
    direct = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    if n < 2 or not chronological:
        return direct
    first = initial.atPose2(0) if dof == 3 else initial.atPose3(0)
    ordered = gtsam.LevenbergMarquardtOptimizer(graph, _chronological(graph, n, steps, first, dof)).optimize()
    return ordered if graph.error(ordered) < graph.error(direct) else direct


def optimise(odometry: np.ndarray, src: np.ndarray, dst: np.ndarray, relative: np.ndarray, noise: Noise, *,
             dof: int = 3, rotation_only: np.ndarray | None = None, probability: float = 0.99,
             runs: np.ndarray | None = None, robust: bool = True, weak_steps: np.ndarray | None = None,
             guessed_steps: np.ndarray | None = None, initial_poses: np.ndarray | None = None,
             mu_step: float = GNC_MU_STEP, finish: bool = True, chronological: bool = True,
             trusted: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(optimised poses (N,4,4), per-closure GNC weight (K,)) for odometry + closures.

    Odometry steps X_i^-1 X_{i+1} (same run) and a prior on each run's first frame are known inliers
    (weak_steps (N-1,) True: a step the odometry does not know, e.g. no registration; it gets a loose
    noise so that closures place the frames after it: PLANAR_GAP_SIGMA_T / _R in 3-DoF, free in 6-DoF;
    guessed_steps (N-1,) a step's kind (STEP_*; bool: predicted): a guess, not a measurement, at its
    guess_sigmas); the
    closures are weighed by GNC with a truncated-least-squares loss whose inlier threshold is the
    chi-square bound at `probability`. robust=False: plain Levenberg-Marquardt, every weight 1.
    initial_poses: where the solver starts (default: the odometry itself). mu_step: GNC's graduation factor.
    finish: after GNC, solve the odometry and the inlier closures by least squares (_least_squares); False when
    only the weights are wanted (the poses are then GNC's). chronological: every least-squares solve also
    starts from the graph solved in time order and keeps the lower error (_least_squares); False = from the
    given start alone. trusted (K,) bool: closures taken as inliers, as the odometry (weight 1)."""
    import gtsam

    X = np.asarray(odometry, dtype=np.float64)
    n = len(X)
    if dof == 3:
        X = planarise(X)
    src = np.asarray(src, dtype=np.int64)
    dst = np.asarray(dst, dtype=np.int64)
    Z = np.asarray(relative, dtype=np.float64).reshape(-1, 4, 4)
    k = len(src)
    rot_only = np.zeros(k, dtype=bool) if rotation_only is None else np.asarray(rotation_only, dtype=bool)
    runs = np.zeros(n, dtype=np.int64) if runs is None else np.asarray(runs)
    Between = gtsam.BetweenFactorPose2 if dof == 3 else gtsam.BetweenFactorPose3
    Prior = gtsam.PriorFactorPose2 if dof == 3 else gtsam.PriorFactorPose3
    diag = gtsam.noiseModel.Diagonal.Sigmas
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    start = X if initial_poses is None else np.asarray(initial_poses, dtype=np.float64)
    if dof == 3:
        start = planarise(start)
    for i in range(n):
        initial.insert(i, _gtsam_pose(start[i], dof))
    known = []
    first_prior = diag(_sigmas(1e-3, 1e-4, dof))
    loose_prior = diag(_sigmas(1e4, 10.0, dof))  # later runs: placed by closures, not by the prior
    for i in range(n):
        if i == 0 or runs[i] != runs[i - 1]:
            known.append(graph.size())
            graph.add(Prior(i, _gtsam_pose(X[i], dof), first_prior if i == 0 else loose_prior))
    odo_noise = diag(_sigmas(noise.odom_t, noise.odom_r, dof))
    # planar: a gap still moved a robot by about a step, not anywhere; left free, the chain after a gap in a
    # stretch with few closures turned as a whole (freiburg-campus, README)
    unknown_step = diag(_sigmas(*((PLANAR_GAP_SIGMA_T, PLANAR_GAP_SIGMA_R) if dof == 3 else (100.0, math.pi)), dof))
    weak = np.zeros(max(n - 1, 0), dtype=bool) if weak_steps is None else np.asarray(weak_steps, dtype=bool)
    guessed = (np.zeros(max(n - 1, 0), dtype=np.int64) if guessed_steps is None
               else np.asarray(guessed_steps, dtype=np.int64))
    guessed_noise = {kind: diag(_sigmas(t, r, dof)) for kind, (t, r) in GUESS_SIGMAS.items()}
    steps = invert_se3(X[:-1]) @ X[1:]
    for i in range(n - 1):
        if runs[i] == runs[i + 1]:
            known.append(graph.size())
            step_noise = unknown_step if weak[i] else guessed_noise[int(guessed[i])] if guessed[i] else odo_noise
            graph.add(Between(i, i + 1, _gtsam_pose(steps[i], dof), step_noise))
    full = diag(_sigmas(noise.closure_t, noise.closure_r, dof))
    rot = diag(_sigmas(1e3, noise.closure_r, dof))  # translation unknown: effectively unconstrained
    closure_index = []
    trusted = np.zeros(k, dtype=bool) if trusted is None else np.asarray(trusted, dtype=bool)
    for c in range(k):
        measured = planarise(Z[c]) if dof == 3 else Z[c]
        if trusted[c]:
            known.append(graph.size())
        closure_index.append(graph.size())
        graph.add(Between(int(src[c]), int(dst[c]), _gtsam_pose(measured, dof), rot if rot_only[c] else full))
    if k == 0 or not robust:
        result = _least_squares(graph, initial, steps, dof, chronological)
        weights = np.ones(k)
    else:
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(LM_ITERATIONS)
        params = gtsam.GncLMParams(lm)
        params.setLossType(gtsam.GncLossType.TLS)
        params.setLambdaStep(mu_step)
        params.setKnownInliers(known)
        optimizer = gtsam.GncLMOptimizer(graph, initial, params)
        optimizer.setInlierCostThresholdsAtProbability(probability)
        result = optimizer.optimize()
        weights = np.asarray(optimizer.getWeights(), dtype=np.float64)[closure_index]
        weights[trusted] = 1.0
        # GNC's short inner solves decide the inliers but can stop short of the minimum when the odometry
        # starts far off (chained registrations drift tens of metres): finish with plain least squares
        # over the odometry and the inlier closures, from where GNC ended
        if finish:
            inliers = gtsam.NonlinearFactorGraph()
            for f in known + [closure_index[c] for c in np.flatnonzero(weights > 0.5)]:
                inliers.add(graph.at(f))
            result = _least_squares(inliers, result, steps, dof, chronological)
    poses = np.stack([_matrix(result.atPose2(i) if dof == 3 else result.atPose3(i), dof) for i in range(n)])
    return poses, weights


def odometry_segments(runs: np.ndarray, gaps: np.ndarray) -> np.ndarray:
    """(N,) one id per unbroken stretch of the odometry: a new one at every run and at every gap (a frame with
    no registration to an earlier one)."""
    runs = np.asarray(runs, dtype=np.int64)
    return runs * (len(runs) + 1) + np.cumsum(np.asarray(gaps, dtype=np.int64))


def segment_run_and_gaps(segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(run, failed links before the frame), each (N,), read back from odometry_segments' ids (at most N gaps,
    so the count never reaches the next run's offset)."""
    segments = np.asarray(segments, dtype=np.int64)
    return np.divmod(segments, len(segments) + 1)


def tied_to_a_neighbour(segments: np.ndarray) -> np.ndarray:
    """(N,) bool: frames whose odometry segment (segments (N,): one id per unbroken stretch of the chain) holds
    another frame. A frame alone in its segment floats in the pose graph: a closure to it passes any check."""
    _, segment_of, size = np.unique(np.asarray(segments), return_inverse=True, return_counts=True)
    return size[segment_of] > 1


def check_closures(odometry: np.ndarray, src: np.ndarray, dst: np.ndarray, relative: np.ndarray, *,
                   noise: Noise = Noise(), dof: int = 3, method: str = "pcm+gnc",
                   rotation_only: np.ndarray | None = None, probability: float = 0.99,
                   runs: np.ndarray | None = None, weak_steps: np.ndarray | None = None,
                   guessed_steps: np.ndarray | None = None, min_clique: int = 2, mu_step: float = GNC_MU_STEP,
                   finish: bool = True, chronological: bool = True,
                   trusted: np.ndarray | None = None) -> ConsistencyResult:
    """Which closures are consistent with the odometry and with each other, and the optimised poses.

    method: "pcm+gnc" (PCM's largest consistent set, then GNC over it: a closure must pass both),
    "gnc" (GNC over all closures), "pcm" (PCM only; poses optimised over the kept set without a robust
    loss), "none" (every closure kept; plain least squares). A PCM set smaller than `min_clique` keeps
    nothing: a lone closure cannot be checked against another; nor is a closure to a frame alone in its
    odometry segment (runs and weak_steps cut the chain) ever consistent. weak_steps (N-1,) bool: odometry steps
    that are unknown (see optimise); PCM does not test loops across them. guessed_steps (N-1,) bool: steps
    predicted, not measured (see optimise and pairwise_consistency). finish, chronological, trusted (closures
    taken as inliers; PCM keeps them too): as in optimise."""
    if method not in METHODS:
        raise ValueError(f"method {method!r}: one of {', '.join(METHODS)}")
    if dof not in (3, 6):
        raise ValueError("dof must be 3 (planar, Pose2) or 6 (Pose3)")
    X = np.asarray(odometry, dtype=np.float64)
    src = np.asarray(src, dtype=np.int64)
    dst = np.asarray(dst, dtype=np.int64)
    Z = np.asarray(relative, dtype=np.float64).reshape(-1, 4, 4)
    k = len(src)
    if dof == 3:
        X, Z = planarise(X), planarise(Z)
    rot_only = np.zeros(k, dtype=bool) if rotation_only is None else np.asarray(rotation_only, dtype=bool)
    seconds = {}
    kept = np.ones(k, dtype=bool)
    n = len(X)
    runs = np.zeros(n, dtype=np.int64) if runs is None else np.asarray(runs, dtype=np.int64)
    weak = np.zeros(max(n - 1, 0), dtype=bool) if weak_steps is None else np.asarray(weak_steps, dtype=bool)
    segments = odometry_segments(runs, np.concatenate([[False], weak])[:n])
    guessed = None if guessed_steps is None else np.concatenate([[0], np.asarray(guessed_steps, dtype=np.int64)])[:n]
    if method in ("pcm+gnc", "pcm") and k:
        t0 = time.perf_counter()
        adjacency = pairwise_consistency(X, src, dst, Z, noise, dof=dof, rotation_only=rot_only,
                                         probability=probability, runs=segments, guessed=guessed)
        kept = max_clique(adjacency)
        if kept.sum() < min_clique:
            kept[:] = False
        if trusted is not None:
            kept |= np.asarray(trusted, dtype=bool)
        seconds["pcm"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sel = np.flatnonzero(kept)
    poses, w = optimise(X, src[sel], dst[sel], Z[sel], noise, dof=dof, rotation_only=rot_only[sel],
                        probability=probability, runs=runs, robust=method in ("pcm+gnc", "gnc"), weak_steps=weak,
                        guessed_steps=guessed_steps, mu_step=mu_step, finish=finish, chronological=chronological,
                        trusted=None if trusted is None else np.asarray(trusted, dtype=bool)[sel])
    seconds["optimise"] = time.perf_counter() - t0
    weight = np.full(k, np.nan)
    weight[sel] = w
    consistent = kept.copy()
    consistent[sel] = w > 0.5
    # a frame alone between two failed registrations floats in the graph: a closure to it agrees with any
    # motion, so the check says nothing about it (csail: 2 of the 4 such closures it kept were 19 m off; one
    # such wrong closure seeded four more onto its frame in expand)
    tied = tied_to_a_neighbour(segments)
    unchecked = ~(tied[src] & tied[dst]) if k else np.zeros(0, dtype=bool)
    consistent &= ~unchecked
    return ConsistencyResult(consistent=consistent, poses=poses, pcm_kept=kept, gnc_weight=weight,
                             unchecked=unchecked, seconds=seconds)


def check_with(settings: dict, odometry: np.ndarray, gaps: np.ndarray, runs: np.ndarray, src: np.ndarray,
               dst: np.ndarray, relative: np.ndarray, dof: int, trusted: np.ndarray | None = None,
               guessed: np.ndarray | None = None) -> np.ndarray:
    """(K,) bool: the closures check_closures keeps under the consistency stage's method and noise settings
    (settings: its method, probability and noise keys), gaps (N,) the frames without a registration,
    trusted (K,) the closures taken as inliers, guessed (N,) the kind of the step into each frame (STEP_*)."""
    return check_closures(odometry, src, dst, relative, noise=noise_from(settings), dof=dof, method=settings["method"],
                          probability=settings["probability"], runs=runs, weak_steps=gaps[1:], finish=False,
                          trusted=trusted, guessed_steps=None if guessed is None else guessed[1:]).consistent


def keep_pairs(settings: dict, odometry: np.ndarray, gaps: np.ndarray, runs: np.ndarray, earlier: tuple,
               pairs: np.ndarray, poses: np.ndarray, strong: np.ndarray, weak: np.ndarray, check: str = "all",
               order: str = "together", max_gaps: int = 0, guessed: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """(K,) bool, (K,) bool: which of the pairs (K, 2) with relative poses (K, 4, 4), strong (over the null's
    threshold) or weak (only over its far half's), are accepted under verify.graph_check (`check`: all = the
    graph must keep every one, weak = the weak ones) and verify.graph_weak (`order`), the graph of the
    odometry, the earlier closures (src, dst, relative) and these (check_with). order together: one graph
    judges them all; after: the strong ones first, then the weak ones against every closure kept so far taken
    as an inlier, and only where the odometry or those closures tie their frames (tied_by): a cluster of wrong
    weak pairs that agree with each other can then neither outvote the right ones nor join stretches nothing
    else joins; max_gaps: as tied_by; guessed: as check_with. The second array: the weak pairs the graph did not
    contradict but refused because nothing ties their frames (after only)."""
    earlier_src, earlier_dst, earlier_relative = earlier
    untied = np.zeros(len(strong), dtype=bool)

    def judged(closures: np.ndarray, trusted: np.ndarray | None = None) -> np.ndarray:
        held = np.flatnonzero(trusted) if trusted is not None else np.zeros(0, dtype=np.int64)
        now = np.flatnonzero(closures & ~trusted) if trusted is not None else np.flatnonzero(closures)
        rows = np.r_[held, now]
        src, dst = np.r_[earlier_src, pairs[rows, 0]], np.r_[earlier_dst, pairs[rows, 1]]
        known = None if trusted is None else np.arange(len(src)) < len(earlier_src) + len(held)
        kept = np.zeros(len(closures), dtype=bool)
        if len(now):
            relative = np.concatenate([earlier_relative, poses[rows]])
            kept[now] = check_with(settings, odometry, gaps, runs, src, dst, relative, dof=3,
                                   trusted=known, guessed=guessed)[len(src) - len(now):]
        if trusted is not None and len(now):
            tied = tied_by(odometry_segments(runs, gaps), pairs[now, 0], pairs[now, 1], src[known], dst[known],
                           max_gaps)
            untied[now] = kept[now] & ~tied
            kept[now] &= tied
        return kept

    strong, weak = np.asarray(strong, dtype=bool), np.asarray(weak, dtype=bool)
    if order == "together":
        kept = judged(strong | weak)
        return ((kept & strong) if check == "all" else strong) | (weak & kept), untied
    kept_strong = judged(strong) if check == "all" else strong.copy()
    return kept_strong | (judged(weak, trusted=kept_strong) if weak.any() else np.zeros_like(weak)), untied


def tied_by(segments: np.ndarray, src: np.ndarray, dst: np.ndarray, by_src: np.ndarray, by_dst: np.ndarray,
            max_gaps: int = 0) -> np.ndarray:
    """(K,) bool: pairs (src, dst) whose frames lie in one unbroken stretch of the odometry (segments (N,), one
    id per stretch, odometry_segments), or in one run with at most max_gaps failed links between them, or in
    stretches that the closures (by_src, by_dst) join, directly or through others: only there can the motion
    and those closures check a pair. Across a few failed links the pairs that cross them still check each
    other through the odometry on either side (aces' pair bench: 199 right pairs cross its one failed link,
    none of them tied otherwise); across many the stretches float (freiburg-campus: its wrong clusters cross 5
    or more)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    _, segment = np.unique(np.asarray(segments), return_inverse=True)
    a, b = segment[np.asarray(by_src, dtype=np.int64)], segment[np.asarray(by_dst, dtype=np.int64)]
    count = int(segment.max()) + 1 if len(segment) else 0
    _, component = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(count, count)), directed=False)
    src, dst = np.asarray(src, dtype=np.int64), np.asarray(dst, dtype=np.int64)
    run, gaps_before = segment_run_and_gaps(segments)
    few_gaps = (run[src] == run[dst]) & (np.abs(gaps_before[dst] - gaps_before[src]) <= max_gaps)
    return few_gaps | (component[segment[src]] == component[segment[dst]])


# --------------------------------------------------------------------------------------------------
# evaluation helper


def ate_rigid(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Absolute trajectory error: RMSE of positions after the best rigid alignment (rotation +
    translation, no scale; Umeyama / Horn) of `estimate` onto `truth`."""
    P = np.asarray(estimate, dtype=np.float64)[:, :3, 3]
    Q = np.asarray(truth, dtype=np.float64)[:, :3, 3]
    mp, mq = P.mean(0), Q.mean(0)
    H = (P - mp).T @ (Q - mq)
    U, _, Vt = np.linalg.svd(H)
    S = np.eye(3)
    S[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ S @ U.T
    aligned = (P - mp) @ R.T + mq
    return float(np.sqrt(((aligned - Q) ** 2).sum(1).mean()))
