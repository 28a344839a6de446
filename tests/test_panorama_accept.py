"""Panorama acceptance: a passing pair stays when it is the best passing pair of one of its frames."""
from __future__ import annotations

import numpy as np

from stages.geometry.paircheck import best_per_frame


def test_best_per_frame_drops_pairs_that_are_neither_frames_best():
    # frame 0's candidates 10 and 11 (views along the street): 0-11 is frame 0's best; 0-10 is not, and
    # frame 10 has a better pair of its own (10-30), so 0-10 goes; a failed pair never stays, even with
    # the highest score
    src = np.array([0, 0, 10, 7])
    dst = np.array([10, 11, 30, 20])
    score = np.array([80.0, 120.0, 100.0, 300.0])
    passed = np.array([True, True, True, False])
    assert best_per_frame(src, dst, score, passed).tolist() == [False, True, True, False]
    # once 10-30 fails, 0-10 is frame 10's best passing pair again
    assert best_per_frame(src, dst, score, np.array([True, True, False, False])).tolist() == [True, True, False, False]
    # mutual: 0-11 is the best of 0 and of 11; 10-30 of 10 and of 30; 0-10 of neither
    assert best_per_frame(src, dst, score, passed, mutual=True).tolist() == [False, True, True, False]
    # 5-11 (70) is frame 5's only pair, but 11's best is 0-11: not mutual, though the best of one frame
    src2, dst2 = np.array([0, 5]), np.array([11, 11])
    assert best_per_frame(src2, dst2, np.array([120.0, 70.0]), np.array([True, True]), mutual=True).tolist() == [True, False]
    assert best_per_frame(src2, dst2, np.array([120.0, 70.0]), np.array([True, True])).tolist() == [True, True]


def test_best_per_frame_ties_and_empty():
    kept = best_per_frame(np.array([0, 0]), np.array([1, 2]), np.array([5.0, 5.0]), np.array([True, True]))
    assert kept.tolist() == [True, True]  # 0-1 is frame 0's best (first of the tie), 0-2 is frame 2's
    assert best_per_frame(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, bool)).tolist() == []



def test_panorama_pairs_pass_the_inlier_threshold_then_only_a_frames_best_stays():
    from schemas.config import VerifyConfig
    from stages.verify import accept_panorama_pairs

    cfg = VerifyConfig().model_dump()
    assert (cfg["panorama_threshold"], cfg["panorama_min_inliers"], cfg["panorama_pairs"]) == ("parallax", 60, "mutual")
    cfg.update(panorama_threshold="inliers", panorama_pairs="either")
    src, dst = np.array([0, 0, 10, 3, 4]), np.array([10, 11, 30, 40, 41])
    ok = np.array([True, True, True, True, False])
    score = np.array([80.0, 120.0, 100.0, 59.0, 300.0])
    eps = np.array([160.0, 160.0, 90.0, 50.0, 50.0])  # the paper's eps: temporal neighbours share the light
    accepted, threshold, why = accept_panorama_pairs(src, dst, ok, score, eps, cfg)
    # 0-10 is neither frame's best and below eps; 10-30 and 3-40 (59 inliers, under 60) score like
    # temporal pairs of their frames (eps 90, 50): kept
    assert accepted.tolist() == [False, True, True, True, False]
    assert threshold.tolist() == [60.0, 60.0, 90.0, 50.0, 60.0]
    assert why.tolist() == ["below eps and not the best pair of either frame", "", "", "", ""]
    accepted, _, _ = accept_panorama_pairs(src, dst, ok, score, eps, {**cfg, "panorama_pairs": "all"})
    assert accepted.tolist() == [True, True, True, True, False]
    accepted, threshold, _ = accept_panorama_pairs(src, dst, ok, score, eps, {**cfg, "panorama_threshold": "tfvpr"})
    assert accepted.tolist() == [False, False, True, True, False] and threshold[0] == 160.0
    # a pair above eps stays even when it is not a frame's best
    accepted, _, _ = accept_panorama_pairs(np.array([0, 0]), np.array([1, 2]), np.ones(2, bool),
                                           np.array([200.0, 170.0]), np.array([160.0, 160.0]), cfg)
    assert accepted.tolist() == [True, True]
    # mutual (the default): 0-11 is the best of 0 and of 11, 0-10 of neither; 3-40 and 10-30 stay by eps
    accepted, _, _ = accept_panorama_pairs(src, dst, ok, score, eps, {**cfg, "panorama_pairs": "mutual"})
    assert accepted.tolist() == [False, True, True, True, False]


def test_panorama_pairs_below_eps_pass_on_parallax_against_the_temporal_reference():
    from schemas.config import VerifyConfig
    from stages.verify import accept_panorama_pairs

    cfg = VerifyConfig().model_dump()
    assert (cfg["panorama_parallax_lag"], cfg["panorama_parallax_slack"]) == (2, 1.5)
    # frame 0 seen again at 10, 11 and 12 (views along the street, another light: all below eps); 5-50
    # moves less than its reference but has 40 inliers (under 60); 6-60's parallax is unknown
    src, dst = np.array([0, 0, 0, 5, 6]), np.array([10, 11, 12, 50, 60])
    ok = np.ones(5, bool)
    score = np.array([90.0, 120.0, 70.0, 40.0, 200.0])
    eps = np.full(5, 160.0)
    parallax = np.array([0.09, 0.12, 0.16, 0.05, np.nan])  # radians
    reference = np.full(5, 0.10)  # the frames' neighbours two frames apart move 0.10 rad
    accepted, threshold, why = accept_panorama_pairs(src, dst, ok, score, eps, cfg, parallax, reference)
    # 0-10 moves less than the reference: kept although 0-11 has more inliers; 0-11 (1.2x) is frame 11's
    # closest pair but not frame 0's (0-10 is), so not mutual; 0-12 (1.6x) is past the slack
    assert accepted.tolist() == [True, False, False, False, True]  # 6-60 stays by eps (200 >= 160)
    assert why.tolist()[:4] == ["", "views further apart than the temporal neighbours' reference",
                                "views further apart than the temporal neighbours' reference", "below threshold"]
    assert threshold.tolist() == [60.0, 60.0, 60.0, 60.0, 160.0]
    # without 0-10, 0-11 is the closest pair of both its frames and within the slack
    keep = np.array([1, 2, 3, 4])
    accepted, _, _ = accept_panorama_pairs(src[keep], dst[keep], ok[keep], score[keep], eps[keep], cfg,
                                           parallax[keep], reference[keep])
    assert accepted.tolist() == [True, False, False, True]
    # a frame pair without a reference (nan) passes on parallax never
    accepted, _, _ = accept_panorama_pairs(src[:1], dst[:1], ok[:1], score[:1], eps[:1], cfg, parallax[:1],
                                           np.array([np.nan]))
    assert accepted.tolist() == [False]
    # an earlier epoch already accepted 0-9 at 0.08 rad: frame 0's closest pair is known, so 0-11 (1.2x),
    # the best of what a later epoch proposes, is no longer the closest of frame 0
    accepted, _, _ = accept_panorama_pairs(src[keep], dst[keep], ok[keep], score[keep], eps[keep], cfg,
                                           parallax[keep], reference[keep],
                                           earlier=(np.array([0]), np.array([9]), np.array([0.08])))
    assert accepted.tolist() == [False, False, False, True]
    # an earlier pair of other frames changes nothing
    accepted, _, _ = accept_panorama_pairs(src[keep], dst[keep], ok[keep], score[keep], eps[keep], cfg,
                                           parallax[keep], reference[keep],
                                           earlier=(np.array([70]), np.array([90]), np.array([0.01])))
    assert accepted.tolist() == [True, False, False, True]


def test_parallax_reference_is_the_median_of_the_frames_lag_pairs():
    from stages.calibrate import parallax_reference

    # temporal checks of 5 frames: lags 1 and 2; 2-4 failed, so frame 4 has no lag-2 check that passed
    src = np.array([0, 1, 2, 3, 0, 1, 2])
    dst = np.array([1, 2, 3, 4, 2, 3, 4])
    parallax = np.array([0.01, 0.01, 0.01, 0.01, 0.10, 0.20, 0.50])
    ok = np.array([True, True, True, True, True, True, False])
    reference = parallax_reference(5, src, dst, parallax, ok, lag=2)
    # frame 0: 0-2 (0.10); 1: 1-3 (0.20); 2: 0-2 only (2-4 failed); 3: 1-3; 4: none -> the median (0.15)
    np.testing.assert_allclose(reference, [0.10, 0.20, 0.10, 0.20, 0.15], rtol=1e-6)
    # no check at that lag at all: no reference (verify then accepts on eps only)
    assert np.isnan(parallax_reference(3, src[:2], dst[:2], parallax[:2], ok[:2], lag=2)).all()
