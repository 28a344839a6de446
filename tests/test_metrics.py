"""Metrics on hand-built cases with known answers, plus a check on real CARMEN poses."""
from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from stages.geometry.se3 import xyzrpy_to_se3
from stages.evaluation.metrics import (absolute_trajectory_error, edge_precision, ground_truth_neighbours,
                            heading_diversity, recall_at_k, retrieve, revisit_coverage)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def csr(neighbours: list[list[int]]):
    indptr = np.cumsum([0] + [len(n) for n in neighbours]).astype(np.int64)
    indices = np.array([j for n in neighbours for j in sorted(n)], dtype=np.int64)
    return indptr, indices


def rows_of(indptr, indices):
    return [indices[indptr[i]:indptr[i + 1]].tolist() for i in range(len(indptr) - 1)]


# --------------------------------------------------------------------------- ground truth
def test_ground_truth_excludes_self_and_temporal_window():
    # frames 0..4 walk along x 1 m apart; frame 5 comes back to x = 0.2
    positions = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0], [0.2, 0, 0]], float)
    indptr, indices = ground_truth_neighbours(positions, radius=2.0, exclude_window=1)
    assert rows_of(indptr, indices) == [[2, 5], [3, 5], [0, 4, 5], [1], [2], [0, 1, 2]]
    indptr, indices = ground_truth_neighbours(positions, radius=2.0, exclude_window=3)
    assert rows_of(indptr, indices) == [[5], [5], [], [], [], [0, 1]]


def test_ground_truth_window_only_applies_within_a_run():
    positions = np.zeros((4, 3))  # all at one spot
    runs = np.array([0, 0, 1, 1])
    indptr, indices = ground_truth_neighbours(positions, radius=0.5, exclude_window=5, runs=runs)
    assert rows_of(indptr, indices) == [[2, 3], [2, 3], [0, 1], [0, 1]]


def test_ground_truth_degenerate_sizes():
    indptr, indices = ground_truth_neighbours(np.zeros((1, 3)), 1.0, 0)
    assert indptr.tolist() == [0, 0] and indices.size == 0
    indptr, indices = ground_truth_neighbours(np.zeros((0, 3)), 1.0, 0)
    assert indptr.tolist() == [0] and indices.size == 0


# --------------------------------------------------------------------------- retrieval
def test_retrieve_skips_window_sorts_by_distance_and_pads():
    desc = np.array([[0.0], [0.1], [5.0], [0.3], [9.0]], dtype=np.float32)
    idx, dist = retrieve(desc, k=3, exclude_window=1)
    assert idx.dtype == np.int64 and dist.dtype == np.float32
    # frame 0: 1 is in its window; next closest 3 (0.3), then 2 (5.0), then 4 (9.0)
    assert idx[0].tolist() == [3, 2, 4]
    np.testing.assert_allclose(dist[0], [0.3, 5.0, 9.0], rtol=1e-5)  # L2, not squared
    # frame 2: 1 and 3 excluded, left: 0 (5.0), 4 (4.0)
    assert idx[2].tolist() == [4, 0, -1]
    assert math.isinf(dist[2, 2])


def test_retrieve_window_respects_runs():
    desc = np.array([[0.0], [0.1], [0.2]], dtype=np.float32)
    idx, _ = retrieve(desc, k=2, exclude_window=2, runs=[0, 0, 1])
    assert idx[0].tolist() == [2, -1]  # 1 is its window, 2 is another run
    assert idx[2].tolist() == [1, 0]


def test_retrieve_large_window_still_fills_k():
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(200, 8)).astype(np.float32)
    idx, dist = retrieve(desc, k=10, exclude_window=20)
    assert (idx >= 0).all()
    assert (np.abs(idx - np.arange(200)[:, None]) > 20).all()
    assert (np.diff(dist, axis=1) >= 0).all()
    # brute force agreement
    full = np.linalg.norm(desc[:, None] - desc[None], axis=2)
    mask = np.abs(np.arange(200)[:, None] - np.arange(200)[None]) <= 20
    full[mask] = np.inf
    np.testing.assert_allclose(dist, np.sort(full, axis=1)[:, :10], rtol=1e-4, atol=1e-5)


# --------------------------------------------------------------------------- recall
def test_recall_known_answer_and_queries_without_ground_truth():
    gt = csr([[3], [4], [], [0], [1]])
    retrieved = np.array([
        [3, 1, 2],   # hit at rank 1
        [2, 0, 4],   # hit at rank 3
        [0, 1, 3],   # no GT: not a query
        [2, 1, 4],   # miss
        [-1, -1, -1],  # padding never hits
    ])
    out = recall_at_k(retrieved, *gt, ks=(1, 3))
    assert out["n_queries"] == 4 and out["n_without_ground_truth"] == 1
    assert out["recall@1"] == pytest.approx(1 / 4)
    assert out["recall@3"] == pytest.approx(2 / 4)
    per = out["per_frame_recall@10"]
    assert per.shape == (5,) and math.isnan(per[2])
    assert per[[0, 1, 3, 4]].tolist() == [1.0, 1.0, 0.0, 0.0]


def test_recall_rejects_k_beyond_retrievals():
    with pytest.raises(ValueError):
        recall_at_k(np.zeros((2, 3), int), *csr([[1], [0]]), ks=(5,))


def test_recall_with_no_queries_is_nan():
    out = recall_at_k(np.array([[1], [0]]), *csr([[], []]), ks=(1,))
    assert math.isnan(out["recall@1"]) and out["n_queries"] == 0


# --------------------------------------------------------------------------- heading diversity
def hd_case(query_yaw_deg, others_deg, correct_mask, n_retrieved=None):
    """Query 0 with ground truth = all other frames; retrieved = others in order, then wrong ones."""
    yaws_deg = [query_yaw_deg] + list(others_deg)
    n_true = len(others_deg)
    n_wrong = len(others_deg)
    yaws = np.deg2rad(np.array(yaws_deg + [query_yaw_deg] * n_wrong, dtype=float))
    n = len(yaws)
    # frames 1..n_true are GT of 0; frames after are elsewhere (no GT for anyone else)
    gt_rows = [list(range(1, n_true + 1))] + [[] for _ in range(n - 1)]
    retrieved = np.full((n, n_true), -1, dtype=np.int64)
    wrong = iter(range(n_true + 1, n))
    retrieved[0] = [j if ok else next(wrong) for j, ok in zip(range(1, n_true + 1), correct_mask)]
    return heading_diversity(retrieved, *csr(gt_rows), yaws)


def test_hd_five_of_six_bins():
    # bin centres 67.5 .. 292.5 deg (bins 1..6); bin 6 is not retrieved correctly
    others = [67.5 + 45 * m for m in range(6)]
    out = hd_case(0.0, others, [True] * 5 + [False])
    assert out["hd_mean"] == pytest.approx(5 / 6)
    assert out["n_queries"] == 1 and out["n_diverse_gt"] == 1


def test_hd_all_six_bins_reachable_and_query_yaw_irrelevant():
    others = [67.5 + 45 * m for m in range(6)]
    assert hd_case(0.0, others, [True] * 6)["hd_mean"] == pytest.approx(1.0)
    shifted = [(o + 200.0) for o in others]
    assert hd_case(200.0, shifted, [True] * 6)["hd_mean"] == pytest.approx(1.0)


def test_hd_wrap_around_350_vs_10_is_same_heading():
    # 350 vs 10 deg (either way round) is a 20 deg turn: bin 0 or 7, never diverse
    assert hd_case(350.0, [10.0], [True])["hd_mean"] == 0.0
    assert hd_case(10.0, [350.0], [True])["hd_mean"] == 0.0
    # angles given outside [0, 360) wrap the same way
    assert hd_case(-10.0, [370.0], [True])["hd_mean"] == 0.0
    # 10 vs 60 deg: 50 deg turn -> bin 1
    assert hd_case(10.0, [60.0], [True])["hd_mean"] == pytest.approx(1 / 6)
    # 60 vs 10 deg: -50 = 310 deg -> bin 6
    assert hd_case(60.0, [10.0], [True])["hd_mean"] == pytest.approx(1 / 6)


def test_hd_duplicate_bins_count_once_and_only_top_gt_size_counts():
    # three correct retrievals all around 180 deg -> one bin
    out = hd_case(0.0, [170.0, 175.0, 178.0], [True, True, True])
    assert out["hd_mean"] == pytest.approx(1 / 6)
    # |G| = 1 but the correct one sits at rank 2: it is outside the top-|G| and does not count
    yaws = np.deg2rad([0.0, 180.0, 0.0])
    gt = csr([[1], [0], []])
    retrieved = np.array([[2, 1], [0, 2], [0, 1]])
    out = heading_diversity(retrieved, *gt, yaws)
    assert out["per_frame_hd"][0] == 0.0
    assert out["per_frame_hd"][1] == pytest.approx(1 / 6)
    assert math.isnan(out["per_frame_hd"][2])
    assert out["hd_mean"] == pytest.approx(1 / 12)


def test_hd_diverse_gt_subset():
    # query 0: GT only same-heading -> not in the diverse subset; query 3: GT at 180 deg
    yaws = np.deg2rad([0.0, 5.0, 90.0, 0.0, 180.0])
    gt = csr([[1], [0], [], [4], [3]])
    retrieved = np.array([[1], [0], [0], [4], [3]])
    out = heading_diversity(retrieved, *gt, yaws)
    assert out["n_queries"] == 4 and out["n_diverse_gt"] == 2
    assert out["hd_mean"] == pytest.approx((0 + 0 + 1 / 6 + 1 / 6) / 4)
    assert out["hd_mean_diverse_gt"] == pytest.approx(1 / 6)


# --------------------------------------------------------------------------- edges
def test_edge_precision_and_empty():
    positions = np.array([[0, 0, 0], [1, 0, 0], [10, 0, 0], [10.5, 0, 0]], float)
    out = edge_precision(np.array([[0, 1], [1, 2], [2, 3]]), positions, radius=1.0)
    assert out == {"precision": pytest.approx(2 / 3), "n_edges": 3, "n_correct": 2}
    empty = edge_precision(np.zeros((0, 2), int), positions, radius=1.0)
    assert math.isnan(empty["precision"]) and empty["n_edges"] == 0


def test_revisit_coverage_counts_both_ends_of_correct_edges():
    gt = csr([[5], [4], [], [], [1], [0]])  # frames 0, 1, 4, 5 are revisits
    pairs = np.array([[0, 5],   # correct: covers 0 and 5
                      [1, 2],   # wrong
                      [3, 4]])  # wrong (3 is not in G_4)
    out = revisit_coverage(pairs, *gt)
    assert out == {"share": pytest.approx(0.5), "n_revisit_queries": 4, "n_covered": 2}
    assert revisit_coverage(np.zeros((0, 2), int), *gt)["n_covered"] == 0


# --------------------------------------------------------------------------- ATE
def test_ate_zero_for_rigidly_moved_trajectory_and_positive_for_noise():
    rng = np.random.default_rng(1)
    n = 50
    params = np.column_stack([np.cumsum(rng.normal(size=(n, 3)), axis=0), rng.normal(size=(n, 3))])
    reference = xyzrpy_to_se3(params)
    motion = xyzrpy_to_se3(np.array([5.0, -3.0, 2.0, 0.3, -0.4, 2.0]))
    estimated = motion @ reference
    assert absolute_trajectory_error(estimated, reference) == pytest.approx(0.0, abs=1e-9)
    assert absolute_trajectory_error(estimated, reference, align=False) > 1.0
    noisy = reference.copy()
    noisy[:, :3, 3] += rng.normal(scale=0.1, size=(n, 3))
    ate = absolute_trajectory_error(motion @ noisy, reference)
    assert 0.05 < ate < 0.2


def test_ate_does_not_mirror():
    # a planar trajectory mirrored in y cannot be aligned by a rotation: error must stay
    reference = xyzrpy_to_se3(np.array([[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0],
                                        [3, 2, 1, 0, 0, 0]], float))
    mirrored = reference.copy()
    mirrored[:, 1, 3] *= -1
    assert absolute_trajectory_error(mirrored, reference) > 0.1


# --------------------------------------------------------------------------- real data
def read_carmen_poses(path: Path) -> np.ndarray:
    poses = []
    with gzip.open(path, "rt") as fh:
        for line in fh:
            parts = line.split()
            if parts and parts[0] == "FLASER":
                n = int(parts[1])
                poses.append([float(v) for v in parts[2 + n:5 + n]])
    return np.array(poses)


def test_oracle_retrieval_on_real_carmen_poses():
    log = DATA / "carmen" / "fhw-corrected.log.gz"
    if not log.is_file():
        pytest.skip(f"real data not available at {log}")
    xytheta = read_carmen_poses(log)
    positions = np.column_stack([xytheta[:, :2], np.zeros(len(xytheta))])
    indptr, indices = ground_truth_neighbours(positions, radius=2.0, exclude_window=10)
    # descriptors = positions: the nearest admissible frame is within the radius whenever any is
    retrieved, _ = retrieve(positions[:, :2].astype(np.float32), k=10, exclude_window=10)
    recall = recall_at_k(retrieved, indptr, indices)
    assert recall["n_queries"] > 20
    assert recall["recall@1"] == 1.0
    hd = heading_diversity(retrieved, indptr, indices, xytheta[:, 2])
    assert 0.0 <= hd["hd_mean"] <= 1.0 and hd["n_diverse_gt"] > 0
    # random descriptors do much worse
    rng = np.random.default_rng(0)
    random_idx, _ = retrieve(rng.normal(size=(len(xytheta), 8)).astype(np.float32), 10, 10)
    assert recall_at_k(random_idx, indptr, indices)["recall@1"] < 0.5
