"""Odometry chaining, PCM and the GNC pose graph (stages/geometry/posegraph.py) on small synthetic loops."""
from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("gtsam")

from stages.geometry.posegraph import (Noise, ate_rigid, chain_odometry, check_closures, max_clique,  # noqa: E402
                                       pairwise_consistency, odometry_segments, planarise, relative_to_first, se2,
                                       tied_by)


def _inv(T):
    return np.linalg.inv(T)


def loop(n=300, laps=3, radius=10.0):
    """A robot driving `laps` circles: revisits every n / laps frames."""
    per = n // laps
    return np.stack([se2(radius * math.cos(2 * math.pi * i / per), radius * math.sin(2 * math.pi * i / per),
                         2 * math.pi * i / per + math.pi / 2) for i in range(n)])


def drift(gt, rng, bias=0.004, sigma_t=0.02, sigma_r=0.004):
    steps = _inv(gt[:-1]) @ gt[1:]
    out = [gt[0]]
    for s in steps:
        out.append(out[-1] @ s @ se2(rng.normal(0, sigma_t), rng.normal(0, sigma_t), bias + rng.normal(0, sigma_r)))
    return np.stack(out)


def closures(gt, rng, per=100, every=6, false_alone=8, streak=5):
    """True revisits (noisy true relative pose), isolated false ones, and one streak of false closures that
    agree with each other (one shared wrong world offset), like two look-alike corridors."""
    n = len(gt)
    src, dst, rel, good = [], [], [], []
    for i in range(0, n - per, every):
        src.append(i), dst.append(i + per), good.append(True)
        rel.append(_inv(gt[i]) @ gt[i + per] @ se2(rng.normal(0, .05), rng.normal(0, .05), rng.normal(0, .01)))
    for _ in range(false_alone):
        i = int(rng.integers(0, n - 150))
        j = i + int(rng.integers(60, 140))
        src.append(i), dst.append(j), good.append(False)
        rel.append(se2(rng.normal(0, 0.3), rng.normal(0, 0.3), rng.normal(0, 0.1)))  # "same place", wrongly
    i, j = 20, 160  # 50 frames off a revisit: the circle's far side, ~20 m apart
    W = gt[i] @ se2(0.2, -0.1, 0.05) @ _inv(gt[j])
    for m in range(streak):
        src.append(i + m), dst.append(j + m), good.append(False)
        rel.append(_inv(gt[i + m]) @ W @ gt[j + m])
    return np.array(src), np.array(dst), np.stack(rel), np.array(good)


def test_chain_odometry_uses_next_nearest_edge_when_one_fails():
    gt = relative_to_first(loop(40, laps=1))
    src, dst, rel, ok = [], [], [], []
    for i in range(39):
        for gap in (1, 2):
            if i + gap < 40:
                src.append(i), dst.append(i + gap), rel.append(_inv(gt[i]) @ gt[i + gap])
                ok.append(not (gap == 1 and i == 10))  # 10 -> 11 failed: 9 -> 11 stands in
    # one edge given the other way round (dst < src) with the inverse pose
    src[0], dst[0], rel[0] = dst[0], src[0], _inv(rel[0])
    poses, gap = chain_odometry(40, np.array(src), np.array(dst), np.stack(rel), np.array(ok))
    np.testing.assert_allclose(poses, gt, atol=1e-9)
    assert not gap.any()


def test_chain_odometry_flags_frames_without_edges_and_restarts_runs():
    gt = relative_to_first(loop(20, laps=1))
    src = np.array([i for i in range(19) if i != 5])
    rel = np.stack([_inv(gt[i]) @ gt[i + 1] for i in src])
    runs = np.array([0] * 12 + [1] * 8)
    poses, gap = chain_odometry(20, src, src + 1, rel, runs=runs)
    assert gap.tolist() == [i == 6 for i in range(20)]  # 5 -> 6 missing; 12 starts a run, not a gap
    np.testing.assert_allclose(poses[6], poses[5])
    np.testing.assert_allclose(poses[12], poses[11])  # a new run starts where the last one ended
    np.testing.assert_allclose(_inv(poses[12]) @ poses[19], _inv(gt[12]) @ gt[19], atol=1e-9)


@pytest.mark.parametrize("method", ["gnc", "pcm+gnc"])
def test_planar_check_rejects_false_closures_and_fixes_drift(method):
    rng = np.random.default_rng(1)
    gt = relative_to_first(loop())
    odo = relative_to_first(drift(gt, rng))
    src, dst, rel, good = closures(gt, rng)
    res = check_closures(odo, src, dst, rel, method=method)
    assert res.consistent[good].mean() >= 0.95
    assert not res.consistent[~good].any()
    assert ate_rigid(res.poses, gt) < ate_rigid(odo, gt) / 3
    plain = check_closures(odo, src, dst, rel, method="none")  # the same graph without the check
    assert plain.consistent.all() and ate_rigid(plain.poses, gt) > 3 * ate_rigid(res.poses, gt)


def test_pose3_check_on_a_climbing_loop():
    rng = np.random.default_rng(2)
    flat = loop(240, laps=3)
    gt = flat.copy()
    gt[:, 2, 3] = np.linspace(0, 3, len(gt))  # a ramp: z changes, the 6-DoF graph must keep it
    odo = gt[:1].copy()
    for s in _inv(gt[:-1]) @ gt[1:]:
        d = se2(rng.normal(0, .02), rng.normal(0, .02), 0.004 + rng.normal(0, .004))
        d[2, 3] = rng.normal(0, 0.01)
        odo = np.concatenate([odo, (odo[-1] @ s @ d)[None]])
    gt, odo = relative_to_first(gt), relative_to_first(odo)
    src, dst, rel, good = closures(gt, rng, per=80, every=5)
    res = check_closures(odo, src, dst, rel, dof=6, method="gnc")
    assert res.consistent[good].mean() >= 0.95 and not res.consistent[~good].any()
    assert ate_rigid(res.poses, gt) < ate_rigid(odo, gt) / 3
    assert abs(res.poses[-1, 2, 3] - gt[-1, 2, 3]) < 0.5


def test_rotation_only_closures_judge_the_heading_alone():
    rng = np.random.default_rng(3)
    gt = relative_to_first(loop(200, laps=2))
    odo = relative_to_first(drift(gt, rng, bias=0.002))
    src = np.arange(0, 90, 6)
    dst = src + 100
    rel = _inv(gt[src]) @ gt[dst]
    rel[:, :3, 3] = 0  # panoramas: no metric translation
    wrong = rel.copy()
    wrong[:3] = wrong[:3] @ se2(0, 0, 1.5)[None]  # three with a heading 86 degrees off
    res = check_closures(odo, src, dst, wrong, method="gnc", rotation_only=np.ones(len(src), bool))
    assert res.consistent.tolist() == [False] * 3 + [True] * (len(src) - 3)


def test_pcm_pairs_and_clique():
    rng = np.random.default_rng(4)
    gt = relative_to_first(loop())
    odo = relative_to_first(drift(gt, rng, bias=0.0))
    src, dst, rel, good = closures(gt, rng, streak=0)
    A = pairwise_consistency(planarise(odo), src, dst, planarise(rel), Noise(odom_bias_r=0.0))  # unbiased odometry
    assert (A == A.T).all() and A.diagonal().all()
    assert A[np.ix_(good, good)].mean() > 0.95
    assert A[np.ix_(good, ~good)].mean() < 0.25  # a far-off pair tolerates more drift; the clique decides
    kept = max_clique(A)
    assert (kept == good).mean() > 0.95 and not (kept & ~good).any()
    planted = np.zeros((30, 30), bool)
    planted[:12, :12] = True
    planted[np.arange(30), np.arange(30)] = True
    planted[20, 21] = planted[21, 20] = True
    assert max_clique(planted).tolist() == [True] * 12 + [False] * 18


def test_ate_is_blind_to_a_rigid_motion_and_sees_a_deformation():
    gt = loop(100, laps=1)
    moved = se2(5, -3, 1.0)[None] @ gt
    assert ate_rigid(moved, gt) < 1e-9
    bent = gt.copy()
    bent[50:, 0, 3] += 1.0
    assert 0.3 < ate_rigid(bent, gt) < 0.6


def test_unknown_odometry_steps_let_closures_place_the_frames_after_them():
    rng = np.random.default_rng(5)
    gt = relative_to_first(loop(200, laps=2, radius=40.0))  # 2.5 m steps
    odo = relative_to_first(drift(gt, rng, bias=0.0))
    broken = odo.copy()  # the registration 119 -> 120 failed: frame 120 repeats 119's pose, the rest follows
    broken[120:] = odo[119][None] @ _inv(odo[120])[None] @ odo[120:]
    weak = np.zeros(199, bool)
    weak[119] = True
    src = np.arange(0, 100, 5)
    dst = src + 100
    rel = _inv(gt[src]) @ gt[dst]
    res = check_closures(broken, src, dst, rel, method="gnc", weak_steps=weak)
    assert res.consistent.all()
    assert ate_rigid(res.poses, gt) < 0.3 < ate_rigid(broken, gt)
    trusted = check_closures(broken, src, dst, rel, method="none")  # the repeated pose taken as measured
    assert ate_rigid(trusted.poses, gt) > 2 * ate_rigid(res.poses, gt)


def test_a_predicted_step_is_a_guess_whose_rotation_closures_may_correct_but_not_flip():
    gt = relative_to_first(loop(200, laps=2, radius=40.0))
    src = np.arange(0, 100, 5)
    dst = src + 100
    rel = _inv(gt[src]) @ gt[dst]
    guessed = np.zeros(199, bool)
    guessed[119] = True  # the link 119 -> 120 was predicted from its neighbours, its rotation 15 degrees off

    def turned_at_the_guess(angle: float) -> np.ndarray:  # the odometry, exact but for that step's rotation
        odo = gt.copy()
        odo[120:] = (gt[120] @ se2(0.0, 0.0, angle) @ _inv(gt[120]))[None] @ gt[120:]
        return odo

    odo = turned_at_the_guess(math.radians(15))
    measured = check_closures(odo, src, dst, rel)  # the step taken as measured: the closures across it disagree
    assert not measured.consistent.all()
    res = check_closures(odo, src, dst, rel, guessed_steps=guessed)
    assert res.consistent.all() and ate_rigid(res.poses, gt) < 0.5 < ate_rigid(odo, gt)
    flipped = check_closures(turned_at_the_guess(math.pi), src, dst, rel, guessed_steps=guessed)
    assert not flipped.consistent.all()  # no guess is that wrong: the closures on its two sides disagree


def test_check_closures_refuses_unknown_method_and_dof():
    gt = loop(10, laps=1)
    with pytest.raises(ValueError, match="method"):
        check_closures(gt, [0], [5], gt[:1], method="magic")
    with pytest.raises(ValueError, match="dof"):
        check_closures(gt, [0], [5], gt[:1], dof=4)


@pytest.mark.parametrize("dof", [3, 6])
def test_gnc_mu_step_changes_speed_not_verdicts(dof):
    """GNC_MU_STEP (2.0) against GTSAM's default 1.4 on the drifting loop with lone and streaked false
    closures: the same verdicts and, within a centimetre, the same optimised trajectory."""
    from stages.geometry.posegraph import GNC_MU_STEP

    rng = np.random.default_rng(7)
    gt = relative_to_first(loop())
    odo = relative_to_first(drift(gt, rng))
    src, dst, rel, good = closures(gt, rng)
    default = check_closures(odo, src, dst, rel, dof=dof, method="gnc", mu_step=1.4)
    faster = check_closures(odo, src, dst, rel, dof=dof, method="gnc", mu_step=GNC_MU_STEP)
    assert GNC_MU_STEP > 1.4 and not default.consistent[~good].any()
    np.testing.assert_array_equal(faster.consistent, default.consistent)
    assert ate_rigid(faster.poses, default.poses) < 0.01


def test_a_solve_from_a_twisted_start_still_reaches_the_minimum():
    """Levenberg-Marquardt from a start turned end for end at three frames stops in a local minimum (10.7 m
    ATE here); the graph solved in time order from the odometry steps (posegraph._chronological) does not
    depend on the start, and the solution with the lower graph error is kept."""
    from stages.geometry.posegraph import optimise

    rng = np.random.default_rng(0)
    gt = loop(n=180, laps=3)
    odometry = drift(gt, rng, bias=0.02, sigma_t=0.02, sigma_r=0.005)
    src = np.arange(120)
    dst = src + 60
    twisted = odometry.copy()
    for cut in (45, 100, 150):
        twisted[cut:] = twisted[cut] @ se2(0, 0, math.pi) @ _inv(twisted[cut]) @ twisted[cut:]
    poses, _ = optimise(odometry, src, dst, _inv(gt[src]) @ gt[dst], Noise(), robust=False, initial_poses=twisted)
    assert ate_rigid(poses, gt) < 0.3
    # without the solve in time order, Levenberg-Marquardt from that start stays in the local minimum
    stuck, _ = optimise(odometry, src, dst, _inv(gt[src]) @ gt[dst], Noise(), robust=False, initial_poses=twisted,
                        chronological=False)
    assert ate_rigid(stuck, gt) > 5.0


@pytest.mark.parametrize("method", ["gnc", "pcm+gnc"])
def test_trusted_closures_are_kept_and_judge_the_others(method):
    """verify.graph_weak = after: closures taken as inliers stay kept whatever the others say, and the others
    must agree with them."""
    rng = np.random.default_rng(2)
    gt = relative_to_first(loop())
    odo = relative_to_first(drift(gt, rng))
    src, dst, rel, good = closures(gt, rng, streak=12)
    res = check_closures(odo, src, dst, rel, method=method, trusted=good)
    assert res.consistent[good].all() and not res.consistent[~good].any()
    wrong = np.flatnonzero(~good)[0]
    trusted = good.copy()
    trusted[wrong] = True  # a wrong closure taken as an inlier is kept: the caller answers for what it trusts
    assert check_closures(odo, src, dst, rel, method=method, trusted=trusted).consistent[trusted].all()


def test_tied_by_joins_stretches_of_odometry_through_closures():
    segments = np.repeat([0, 1, 2, 3], 5)  # frames 0-4, 5-9, 10-14 and 15-19, cut by failed links
    src, dst = np.array([1, 2, 6, 3]), np.array([3, 7, 12, 17])
    assert tied_by(segments, src, dst, np.array([4]), np.array([5])).tolist() == [True, True, False, False]
    assert tied_by(segments, src, dst, np.array([4, 9]), np.array([5, 10])).tolist() == [True, True, True, False]
    assert tied_by(segments, src, dst, np.zeros(0, int), np.zeros(0, int)).tolist() == [True, False, False, False]


def test_tied_by_counts_failed_links_within_a_run_but_never_across_runs():
    runs = np.repeat([0, 1], 10)
    gaps = np.zeros(20, dtype=bool)
    gaps[[3, 6, 14]] = True  # run 0: stretches 0-2, 3-5, 6-9; run 1: 10-13, 14-19
    segments = odometry_segments(runs, gaps)
    src, dst = np.array([1, 1, 12, 9]), np.array([4, 7, 15, 10])  # 1 gap, 2 gaps, 1 gap, the next run
    none = np.zeros(0, int)
    assert tied_by(segments, src, dst, none, none).tolist() == [False, False, False, False]
    assert tied_by(segments, src, dst, none, none, max_gaps=1).tolist() == [True, False, True, False]
    assert tied_by(segments, src, dst, none, none, max_gaps=2).tolist() == [True, True, True, False]
    assert tied_by(segments, src, dst, none, none, max_gaps=10 ** 6).tolist() == [True, True, True, False]
    gaps[10] = True  # a run that starts with a failed link, its runs numbered against frame order: never tied
    later_run_first = odometry_segments(1 - runs, gaps)
    assert tied_by(later_run_first, src, dst, none, none, max_gaps=10 ** 6).tolist() == [True, True, True, False]


def test_keep_pairs_refuses_weak_pairs_across_a_gap_as_untied_unless_max_gaps_allows():
    from pipeline.plan import SEED_CHECK_KEYS
    from schemas.config import ConsistencyConfig
    from stages.geometry.posegraph import keep_pairs

    # out along x and back 1 m to the side: frames 0-9 out, 10-19 back; the link into frame 14 failed
    xs = np.r_[np.arange(10.0), np.arange(9.0, -1.0, -1.0)]
    ys = np.r_[np.zeros(10), np.ones(10)]
    headings = np.r_[np.zeros(10), np.full(10, np.pi)]
    truth = np.stack([se2(x, y, t) for x, y, t in zip(xs, ys, headings)])
    gaps = np.zeros(20, dtype=bool)
    gaps[14] = True
    odometry = truth.copy()
    odometry[14:] = truth[13] @ np.linalg.inv(truth[14]) @ truth[14:]  # the chain repeats the pose at the gap
    pairs = np.array([[2, 17], [3, 16], [1, 18]])  # across the gap, the same places
    relative = np.linalg.inv(truth[pairs[:, 0]]) @ truth[pairs[:, 1]]
    settings = ConsistencyConfig().model_dump(include=SEED_CHECK_KEYS)  # the consistency stage's defaults
    earlier = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4, 4)))
    none, weak, runs = np.zeros(3, dtype=bool), np.ones(3, dtype=bool), np.zeros(20, np.int64)
    kept, untied = keep_pairs(settings, odometry, gaps, runs, earlier, pairs, relative, none, weak, "all", "after")
    assert not kept.any() and untied.all()
    kept, untied = keep_pairs(settings, odometry, gaps, runs, earlier, pairs, relative, none, weak, "all", "after",
                              max_gaps=1)
    assert kept.all() and not untied.any()
