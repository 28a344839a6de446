"""Candidates from two descriptor spaces (expand.sources): pair lists, their union, and the plan's nodes."""
from __future__ import annotations

import numpy as np

from stages.learning.labels import csr_union, window_csr
from stages.retrieval.neighbours import top_k_pairs, union_pairs


def test_top_k_pairs_skip_the_temporal_zone_and_decided_pairs():
    n = 40
    rng = np.random.default_rng(0)
    descriptors = np.cumsum(rng.normal(size=(n, 8)), axis=0).astype(np.float32)  # a drive: nearest = temporal
    descriptors[30] = descriptors[3] + 1e-3  # a revisit: frame 30 looks like frame 3
    nonneg = window_csr(np.zeros(n, dtype=np.int64), 4)
    src, dst = top_k_pairs(descriptors, nonneg, k=3)
    assert np.all(src < dst) and len(np.unique(src * n + dst)) == len(src)
    assert np.all(dst - src > 4)  # nothing inside the temporal zone
    assert (3, 30) in set(zip(src.tolist(), dst.tolist()))
    per_frame = np.bincount(np.concatenate([src, dst]), minlength=n)
    assert per_frame.min() >= 3  # k per frame outside the zone, although the nearest ones are inside it
    src2, dst2 = top_k_pairs(descriptors, nonneg, k=3, exclude_codes=np.array([3 * n + 30]))
    assert (3, 30) not in set(zip(src2.tolist(), dst2.tolist()))
    # a known positive (merged into the non-negatives) is not a candidate either
    src3, dst3 = top_k_pairs(descriptors, csr_union(nonneg, np.array([3]), np.array([30])), k=3)
    assert (3, 30) not in set(zip(src3.tolist(), dst3.tolist()))


def test_union_labels_each_pair_by_the_spaces_that_proposed_it():
    n = 100
    src, dst, by = union_pairs(n, (np.array([1, 2]), np.array([50, 60])), (np.array([2, 5]), np.array([60, 70])))
    assert list(zip(src.tolist(), dst.tolist(), by.tolist())) == [(1, 50, "learned"), (2, 60, "both"),
                                                                   (5, 70, "training_free")]
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    src, dst, by = union_pairs(n, empty, empty)
    assert len(src) == len(by) == 0


def test_plan_adds_the_training_free_space_by_default_and_not_when_asked():
    from pipeline.plan import build_plan
    from schemas.config import PipelineConfig

    def nodes(conf):
        return {node.id: node for node in build_plan(conf, [], "lidar", True)}

    default = nodes(PipelineConfig())
    assert "describe" in default and default["expand@1"].deps.get("free") == "describe"
    assert default["describe"].conf["variant"] == "scancontext"
    learned_only = PipelineConfig()
    learned_only.expand.sources = ["learned"]
    plain = nodes(learned_only)
    assert "describe" not in plain and "free" not in plain["expand@1"].deps
    baseline = PipelineConfig()
    baseline.run.variant = "scancontext"
    assert nodes(baseline)["expand@1"].conf["space"] == "training_free"
    panorama = {node.id: node for node in build_plan(PipelineConfig(), [], "panorama", True)}
    assert panorama["describe"].conf["variant"] == "vlad"


def _out_and_back(n_out: int, spacing_back: float, lane: float = 2.0) -> np.ndarray:
    """Poses (N, 4, 4) of a straight drive out along x at 1 m a frame and back on the other lane (y = lane),
    heading turned by 180 degrees, at another spacing."""
    back = np.arange(n_out - 1, -1, -spacing_back)
    xs = np.r_[np.arange(n_out, dtype=np.float64), back]
    poses = np.tile(np.eye(4), (len(xs), 1, 1))
    poses[:, 0, 3] = xs
    poses[n_out:, 1, 3] = lane
    poses[n_out:, :2, :2] = [[-1.0, 0.0], [0.0, -1.0]]
    return poses


def test_one_closure_predicts_the_revisit_around_it_from_both_sides():
    from stages.retrieval.propagate import propagated_pairs

    truth = _out_and_back(40, 0.8)
    n = len(truth)
    drift = truth.copy()  # odometry that is right locally, off by a whole turn and shift between the visits
    turn = np.eye(4)
    turn[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    turn[:3, 3] = [5.0, -7.0, 0.3]
    drift[40:] = turn @ truth[40:]
    i, j = 20, 40 + int(round((39 - 20) / 0.8))  # a verified closure between the two visits
    Z = np.linalg.inv(truth[i]) @ truth[j]
    a, b, predicted, pose = propagated_pairs(drift, np.zeros(n, np.int64), np.array([i]), np.array([j]), Z[None],
                                             window=5, radius=3.0)
    assert np.all(a < b) and (i, j) not in set(zip(a.tolist(), b.tolist()))
    true_gap = np.linalg.norm(truth[a, :3, 3] - truth[b, :3, 3], axis=1)
    assert np.allclose(true_gap, predicted) and np.all(true_gap <= 3.0)
    # the predicted relative pose of each pair is the true one (the drift is the same within a visit)
    assert np.allclose(pose, np.linalg.inv(truth[a]) @ truth[b], atol=1e-9)
    # every frame within 5 of either end gets its nearest frame of the other visit
    assert set(range(i - 5, i + 6)) - {i} <= set(a.tolist()) and set(range(j - 5, j + 6)) - {j} <= set(b.tolist())
    around_i, around_j = np.arange(i - 5, i + 6), np.arange(j - 5, min(j + 6, n))

    def nearest(frame, among):
        return among[np.argmin(np.linalg.norm(truth[among, :3, 3] - truth[frame, :3, 3], axis=1))]

    for frame, partner in zip(a.tolist(), b.tolist()):  # each pair is the nearest seen from one of its ends
        assert nearest(frame, around_j) == partner or nearest(partner, around_i) == frame
    # another recording (run) is not linked by the odometry: nothing crosses into it
    runs = np.r_[np.zeros(18, np.int64), np.ones(n - 18, np.int64)]
    a2, b2, _, _ = propagated_pairs(drift, runs, np.array([i]), np.array([j]), Z[None], window=5, radius=3.0)
    assert a2.min() >= 18
    # a tight radius keeps only pairs predicted that close
    a3, b3, d3, _ = propagated_pairs(drift, np.zeros(n, np.int64), np.array([i]), np.array([j]), Z[None], window=5,
                                     radius=2.05)
    assert 0 < len(a3) < len(a) and d3.max() <= 2.05


def test_a_frame_alone_in_its_odometry_segment_is_not_tied():
    from stages.geometry.posegraph import tied_to_a_neighbour

    # frames 0-1 and 3-5 are chained; frame 2 has no registration to either neighbour, frame 6 is alone in
    # another run (segment ids need not be consecutive)
    segments = np.array([0, 0, 1, 2, 2, 2, 9])
    assert tied_to_a_neighbour(segments).tolist() == [True, True, False, True, True, True, False]


def test_a_stretch_already_joined_is_not_proposed_again():
    from stages.learning.labels import pairs_to_csr
    from stages.retrieval.propagate import joined

    n = 100
    positives = pairs_to_csr(n, np.array([10, 11]), np.array([80, 81]))  # verified: 10-80 and 11-81
    pairs = [(10, 81), (11, 80), (10, 85), (12, 81)]
    a, b = np.array(pairs).T
    # 12 has no positive near 81: a frame the closures have not reached yet is still proposed
    assert joined(positives, a, b, reach=1).tolist() == [True, True, False, False]


def test_plan_propagates_from_the_second_epoch_on_and_not_for_panoramas():
    from pipeline.plan import build_plan
    from schemas.config import PipelineConfig

    def expands(conf, modality="lidar"):
        return {node.id: node for node in build_plan(conf, [], modality, True) if node.stage == "expand"}

    default = expands(PipelineConfig())
    assert "odometry" not in default["expand@1"].conf and "calibration" not in default["expand@1"].deps
    assert default["expand@2"].deps["calibration"] == "calibrate" and default["expand@2"].conf["odometry"] == {
        "choice": "auto", "min_fitness": 0.5}
    # the seeds are checked with the consistency stage's settings (expand.propagation_seeds = consistent)
    assert default["expand@2"].conf["seed_check"]["method"] == PipelineConfig().consistency.method
    unchecked = PipelineConfig()
    unchecked.expand.propagation_seeds = "verified"
    assert "seed_check" not in expands(unchecked)["expand@2"].conf
    assert all("odometry" not in node.conf for node in expands(PipelineConfig(), "panorama").values())
    off = PipelineConfig()
    off.expand.sources = ["learned", "training_free"]
    assert all("odometry" not in node.conf for node in expands(off).values())
