"""Training-free baselines: the batched Scan Context distance, re-ranked retrieval, VLAD, and both variants
end to end through the CLI."""
from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from stages.retrieval.baselines import ShiftDistance, learn_pca, learn_vocabulary, orb_bits, project, scan_context_keys, vlad
from stages.evaluation.metrics import retrieve
from stages.retrieval.neighbours import DescriptorSpace, knn, pair_distances
from stages.geometry.scancontext import ring_key, scan_context_distances
from tests.test_pipeline import cli


def _grids(n=12, rings=6, sectors=16, seed=0):
    rng = np.random.default_rng(seed)
    grids = rng.uniform(1.0, 3.0, size=(n, rings, sectors)) * (rng.random((n, rings, sectors)) < 0.6)
    grids[0, :, :5] = 0.0  # empty columns
    grids[1] = 0.0  # an empty scan
    return grids.astype(np.float32)


def test_shift_distance_equals_the_pairwise_definition():
    grids = _grids()
    rows, cols = np.meshgrid(np.arange(len(grids)), np.arange(len(grids)), indexing="ij")
    got = ShiftDistance(grids, chunk=7)(rows.ravel(), cols.ravel())
    want = [scan_context_distances(grids[a], grids[b]).min() for a, b in zip(rows.ravel(), cols.ravel())]
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_shift_distance_is_zero_for_a_rotated_copy():
    grids = _grids(n=2)
    grids[1] = np.roll(grids[0], 5, axis=1)
    assert ShiftDistance(grids)(np.array([0]), np.array([1]))[0] == pytest.approx(0.0, abs=1e-5)


def test_ring_keys_match_ring_key():
    grids = _grids()
    np.testing.assert_allclose(scan_context_keys(grids), np.stack([ring_key(g) for g in grids]))


def _space(grids, shortlist):
    return DescriptorSpace(scan_context_keys(grids), rerank=ShiftDistance(grids), shortlist=shortlist)


def test_reranked_knn_orders_the_shortlist_by_the_exact_distance():
    grids = _grids(n=30, seed=2)
    space = _space(grids, shortlist=8)
    idx, dist = knn(space, 5)
    exact = ShiftDistance(grids)
    for q in range(len(grids)):
        assert np.all(np.diff(dist[q]) >= 0)
        np.testing.assert_allclose(dist[q], exact(np.full(5, q), idx[q]), atol=1e-6)
        # the best of the shortlist is the best of the shortlist by exact distance
        shortlist, _ = knn(scan_context_keys(grids), 8)
        assert dist[q, 0] == pytest.approx(exact(np.full(8, q), shortlist[q]).min(), abs=1e-6)
    np.testing.assert_allclose(pair_distances(space, idx[:, 0], np.arange(30)), exact(idx[:, 0], np.arange(30)))


def test_retrieve_reranks_then_keeps_the_key_order_with_infinite_distance():
    grids = _grids(n=40, seed=5)
    idx, dist = retrieve(_space(grids, shortlist=4), 10, exclude_window=2)
    plain, _ = retrieve(scan_context_keys(grids), 10, exclude_window=2)
    assert np.all(np.isfinite(dist[:, :4])) and np.all(np.isinf(dist[:, 4:]))
    np.testing.assert_array_equal(idx[:, 4:], plain[:, 4:])
    np.testing.assert_array_equal(np.sort(idx[:, :4], axis=1), np.sort(plain[:, :4], axis=1))
    assert np.all(np.abs(idx - np.arange(40)[:, None]) > 2)  # the temporal window stays excluded


def test_vlad_ignores_feature_order_and_is_unit_length():
    rng = np.random.default_rng(0)
    features = orb_bits(rng.integers(0, 256, size=(400, 32), dtype=np.uint8))
    assert features.shape == (400, 256) and set(np.unique(features)) <= {0.0, 1.0}
    vocabulary = learn_vocabulary(features, 8, 10, seed=0)
    a = vlad(features, vocabulary)
    b = vlad(features[rng.permutation(400)], vocabulary)
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-5)
    assert not np.any(vlad(np.zeros((0, 256), np.float32), vocabulary))
    with pytest.raises(ValueError, match="vocabulary"):
        learn_vocabulary(features[:5], 8, 10, seed=0)


def test_pca_projection_is_unit_length_and_capped_by_the_samples():
    x = np.random.default_rng(1).normal(size=(20, 50)).astype(np.float32)
    mean, components = learn_pca(x, 64)
    assert components.shape == (19, 50)
    np.testing.assert_allclose(np.linalg.norm(project(x, mean, components), axis=1), 1.0, atol=1e-5)


def _metrics(run_dir):
    return json.loads((run_dir / "report" / "metrics.json").read_text())


@pytest.mark.parametrize("variant, dataset", [("scancontext", "sim_lidar"), ("vlad", "sim_panorama")])
def test_baseline_variant_runs_end_to_end(variant, dataset, request, tmp_path):
    data = request.getfixturevalue(dataset)
    run_dir = tmp_path / variant
    result = cli("run", data, "--out", run_dir, "--variant", variant, "--quiet")
    assert result.returncode == 0, result.stderr
    stages = cli("status", run_dir).stdout
    assert "describe" in stages and "train" not in stages  # no network is trained
    for name in ("edges.parquet", "frames.parquet", "graph.graphml", "descriptors.npy", "loop_closures.g2o",
                 "deepmapping2/group_matrix.npy"):
        assert (run_dir / "export" / name).is_file(), name
    assert json.loads((run_dir / "model" / "space.json").read_text())["variant"] == variant
    assert (run_dir / "model" / "baseline.json").is_file()
    metrics = _metrics(run_dir)
    assert metrics["settings"]["variant"] == variant and len(metrics["per_epoch"]) == 1
    # both baselines find revisits on the simulator, and verification only keeps correct ones
    assert metrics["final"]["recall@1"] > 0.5
    edges = pq.read_table(run_dir / "export" / "edges.parquet").to_pydict()
    assert edges["kind"].count("verified") > 0 and metrics["edges"]["verified"]["precision"] >= 0.95
    embed = cli("embed", run_dir / "model", data, "--out", tmp_path / "d.npy")
    assert embed.returncode == 2 and "training-free" in embed.stderr and "Traceback" not in embed.stderr
    rerun = cli("run", data, "--out", run_dir, "--variant", variant)
    assert rerun.returncode == 0 and "ran in" not in rerun.stderr, rerun.stderr


@pytest.mark.parametrize("variant, dataset, needs", [("vlad", "sim_lidar", "panorama"),
                                                     ("scancontext", "sim_panorama", "lidar")])
def test_baseline_refuses_the_other_modality(variant, dataset, needs, request, tmp_path):
    result = cli("run", request.getfixturevalue(dataset), "--out", tmp_path / "r", "--variant", variant)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    lines = [l for l in result.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and f"works on {needs} data" in lines[0], result.stderr
