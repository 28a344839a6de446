"""Label sets as CSR arrays, tau thresholds, candidate expansion and merge."""
from __future__ import annotations

import numpy as np

from stages.calibrate import per_frame_thresholds
from stages.learning.labels import csr_contains, csr_pairs, pairs_to_csr, radius_csr, window_csr
from stages.merge import merge_sets
from stages.retrieval.neighbours import feature_candidates, knn, temporal_thresholds
from stages.temporal import temporal_sets
from stages.verify import accept_pairs


def rows_of(csr):
    indptr, indices = csr
    return [indices[indptr[i]:indptr[i + 1]].tolist() for i in range(len(indptr) - 1)]


def test_window_at_sequence_edges_and_run_boundaries():
    runs = np.array([0, 0, 0, 0, 1, 1, 1])
    assert rows_of(window_csr(runs, 2)) == [[1, 2], [0, 2, 3], [0, 1, 3], [1, 2], [5, 6], [4, 6], [4, 5]]


def test_temporal_positives_and_negatives():
    runs = np.zeros(30, dtype=np.int64)
    sets = temporal_sets(runs, window=5, negative_factor=2)
    pos = rows_of(sets["pos"])
    assert pos[0] == [1, 2, 3, 4, 5] and pos[15] == [10, 11, 12, 13, 14, 16, 17, 18, 19, 20]
    nonneg = rows_of(sets["nonneg"])
    assert nonneg[15] == [j for j in range(5, 26) if j != 15]  # negatives: |i-j| > k*n = 10
    assert 0 not in nonneg[15] and 26 not in nonneg[15]


def test_csr_helpers():
    csr = pairs_to_csr(5, np.array([0, 3, 3]), np.array([2, 1, 1]))
    assert rows_of(csr) == [[2], [3], [0], [1], []]
    assert csr_contains(csr, np.array([0, 2, 1, 4]), np.array([2, 0, 2, 0])).tolist() == [True, True, False, False]
    rows, cols = csr_pairs(csr)
    assert sorted(zip(rows.tolist(), cols.tolist())) == [(0, 2), (1, 3), (2, 0), (3, 1)]
    pts = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0]], dtype=float)
    assert rows_of(radius_csr(pts, 1.5)) == [[1], [0], []]


def test_merge_is_monotone_and_symmetric():
    runs = np.zeros(40, dtype=np.int64)
    sets = temporal_sets(runs, 3, 2)
    merged = merge_sets(sets, np.array([0, 5]), np.array([30, 39]))
    before, after = rows_of(sets["pos"]), rows_of(merged["pos"])
    assert all(set(b) <= set(a) for b, a in zip(before, after))
    assert 30 in after[0] and 0 in after[30] and 39 in after[5] and 5 in after[39]
    assert 30 in rows_of(merged["nonneg"])[0]  # verified pairs leave the negatives
    again = merge_sets(merged, np.array([0]), np.array([30]))
    assert rows_of(again["pos"]) == after


def test_tau_rules_on_hand_made_distances():
    desc = np.array([[0.0], [1.0], [3.0], [10.0]], dtype=np.float32)
    temporal = window_csr(np.zeros(4, dtype=np.int64), 1)
    assert temporal_thresholds(desc, temporal, "max").tolist() == [1, 2, 7, 7]
    assert temporal_thresholds(desc, temporal, "min").tolist() == [1, 1, 2, 7]
    assert temporal_thresholds(desc, temporal, "mean").tolist() == [1, 1.5, 4.5, 7]


def test_eps_rules():
    src, dst, scores = np.array([0, 0, 1]), np.array([1, 2, 2]), np.array([0.9, 0.5, 0.7])
    assert per_frame_thresholds(4, src, dst, scores, "min")[:3].tolist() == pytest_approx([0.5, 0.7, 0.5])
    assert np.isnan(per_frame_thresholds(4, src, dst, scores, "min")[3])
    assert per_frame_thresholds(4, src, dst, scores, "max")[:3].tolist() == pytest_approx([0.9, 0.9, 0.7])
    assert per_frame_thresholds(4, src, dst, scores, "median")[:3].tolist() == pytest_approx([0.7, 0.8, 0.6])


def test_failed_checks_do_not_lower_eps():
    # frame 0: one good temporal check (0.9) and one that failed (score 0): eps_0 is the good one alone
    src, dst, scores, ok = np.array([0, 0, 1]), np.array([1, 2, 2]), np.array([0.9, 0.0, 0.7]), [True, False, True]
    eps = per_frame_thresholds(4, src, dst, scores, "mean", ok=ok)
    assert eps[:3].tolist() == pytest_approx([0.9, 0.8, 0.7])
    assert per_frame_thresholds(4, src, dst, scores, "mean")[0] == pytest_approx(0.45)
    assert np.isnan(per_frame_thresholds(3, src, dst, scores, "mean", ok=[False] * 3)).all()


def pytest_approx(values):
    import pytest

    return pytest.approx(values, abs=1e-6)


def test_accept_rule_needs_eps_and_floors():
    ok = np.array([True, True, True, False, True])
    score = np.array([0.9, 0.6, 0.9, 0.99, 0.9])
    rmse = np.array([0.1, 0.1, 0.5, 0.1, 0.1])
    trans = np.array([1.0, 1.0, 1.0, 1.0, 5.0])
    eps = np.array([0.8, 0.8, 0.8, 0.8, 0.8])
    accepted, _ = accept_pairs("lidar", ok, score, rmse, trans, eps, min_fitness=0.5, max_rmse=0.35,
                               max_translation=3.0, min_inliers=30)
    assert accepted.tolist() == [True, False, False, False, False]
    accepted, _ = accept_pairs("lidar", ok[:1], score[:1], rmse[:1], trans[:1], np.array([np.nan]),
                               min_fitness=0.5, max_rmse=0.35, max_translation=3.0, min_inliers=30)
    assert accepted.tolist() == [False]


def test_knn_excludes_self_and_candidates_respect_tau_and_zone():
    rng = np.random.default_rng(0)
    n = 60
    desc = rng.normal(size=(n, 8)).astype(np.float32)
    desc[50] = desc[2] + 0.001  # a revisit: frame 50 looks like frame 2
    idx, dist = knn(desc, 5)
    assert (idx != np.arange(n)[:, None]).all() and idx[2, 0] == 50
    runs = np.zeros(n, dtype=np.int64)
    sets = temporal_sets(runs, 2, 2)
    found = feature_candidates(desc, sets["temporal"], sets["nonneg"], top_k=5, tau_rule="max", max_per_frame=3)
    pairs = set(zip(found["src"].tolist(), found["dst"].tolist()))
    assert (2, 50) in pairs
    assert all(s < d and d - s > 4 for s, d in pairs)
    assert (found["feature_distance"] < np.maximum(found["tau"][found["src"]], found["tau"][found["dst"]]) + 1e-6).all()
    excluded = feature_candidates(desc, sets["temporal"], sets["nonneg"], top_k=5, tau_rule="max", max_per_frame=3,
                                  exclude_codes=np.array([2 * n + 50]))
    assert (2, 50) not in set(zip(excluded["src"].tolist(), excluded["dst"].tolist()))


def test_hnsw_path_agrees_with_exact_on_easy_data():
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(500, 16)).astype(np.float32)
    exact, _ = knn(desc, 3, exact_max_frames=10_000)
    approx, _ = knn(desc, 3, exact_max_frames=10, chunk=64)
    assert (exact[:, 0] == approx[:, 0]).mean() > 0.95


def test_lidar_null_threshold_from_a_normal_fit():
    """calibrate's LiDAR threshold: a normal through the null's median and 97.5th percentile, so a handful
    of outlying null pairs does not move it, and a heavier upper half raises it; no null pair, no accept."""
    from statistics import NormalDist

    from stages.calibrate import normal_fit

    rng = np.random.default_rng(3)
    scores = rng.normal(0.6, 0.07, 5000)
    centre, spread = normal_fit(scores)
    assert abs(centre - 0.6) < 0.005 and abs(spread - 0.07) < 0.005
    outliers = np.concatenate([scores, np.full(10, 0.99)])  # 0.2 % of look-alike pairs at the top
    assert abs(normal_fit(outliers)[0] - centre) < 0.002 and abs(normal_fit(outliers)[1] - spread) < 0.003
    assert abs(np.quantile(outliers, 0.998) - np.quantile(scores, 0.998)) > 0.05  # the raw quantile jumps
    threshold = centre + spread * NormalDist().inv_cdf(0.998)
    assert abs(threshold - (0.6 + 0.07 * 2.878)) < 0.02
    skewed = np.concatenate([scores[scores <= 0.6], 0.6 + 1.5 * (scores[scores > 0.6] - 0.6)])
    assert normal_fit(skewed)[1] > 1.3 * spread  # the upper half's spread, not the average of both
    assert normal_fit(np.zeros(0))[0] == float("inf")
