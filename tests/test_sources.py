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
