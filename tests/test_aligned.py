"""The learned shortlist's re-ranker: shift-aligned feature-map distance (stages/retrieval/aligned.py)."""
from __future__ import annotations

import numpy as np
import torch

from stages.io.polar import POLAR_CHANNELS, polar_image
from stages.learning.nets import build_network
from stages.learning.training import embed, embed_with_spectra
from stages.retrieval.aligned import AlignedFeatureDistance, aligned_spectrum
from stages.retrieval.neighbours import DescriptorSpace, knn
from tests.test_polar import RINGS, SECTORS, _cloud, _turn


def _brute_force(a: np.ndarray, b: np.ndarray) -> float:
    """1 - max over circular shifts of <a / |a|, roll(b / |b|, s)>, maps (C, H, W)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return 1.0 - max(float((a * np.roll(b, s, axis=-1)).sum()) for s in range(a.shape[-1]))


def test_distance_equals_the_best_correlation_over_turns():
    rng = np.random.default_rng(0)
    maps = rng.uniform(0, 1, size=(6, 5, 2, 12)).astype(np.float32)
    full = AlignedFeatureDistance(aligned_spectrum(maps, 7), width=12)  # 12 // 2 + 1 terms: the whole spectrum
    rows, cols = np.array([0, 1, 2, 3, 4, 5]), np.array([1, 2, 3, 4, 5, 0])
    expected = [_brute_force(maps[i], maps[j]) for i, j in zip(rows, cols)]
    np.testing.assert_allclose(full(rows, cols), expected, atol=1e-5)
    # a map turned by whole columns is the same place; scaled features too (the maps are normalised)
    turned = np.concatenate([maps[:1], np.roll(maps[:1], 5, axis=-1) * 3.0, maps[1:2]])
    distance = AlignedFeatureDistance(aligned_spectrum(turned, 7), width=12)
    same, other = distance(np.array([0, 0]), np.array([1, 2]))
    assert abs(same) < 1e-5 and other > 1e-3
    # fewer terms compare the maps low-passed around the azimuth: a turned map is still the same
    low = AlignedFeatureDistance(aligned_spectrum(turned, 3), width=12)
    same, other = low(np.array([0, 0]), np.array([1, 2]))
    assert abs(same) < 1e-5 and other > 1e-4


def test_embedding_with_spectra_keeps_the_descriptors_and_ranks_a_turned_scan_first():
    torch.manual_seed(0)
    model = build_network("lidar", (8, 16, 32), clusters=4, out_dim=16, input_shape=(POLAR_CHANNELS, RINGS, SECTORS),
                          backbone="polar", pooling="fourier")
    clouds = [_cloud(np.random.default_rng(s)) for s in range(6)]
    images = np.stack([polar_image(c, RINGS, SECTORS, 1.0, 50.0) for c in clouds]
                      + [polar_image(_turn(clouds[2], 13 * 2 * np.pi / SECTORS), RINGS, SECTORS, 1.0, 50.0)])
    descriptors, spectra, width = embed_with_spectra(model, images, frequencies=8, batch_size=4)
    np.testing.assert_allclose(descriptors, embed(model, images, batch_size=4), atol=1e-5)
    assert spectra.shape == (7, 32 * 2, 8) and spectra.dtype == np.complex64  # rows: 12 rings -> 6 -> 3 -> 2
    assert width == SECTORS  # the polar network keeps every sector
    space = DescriptorSpace(descriptors, rerank=AlignedFeatureDistance(spectra, width), shortlist=6)
    idx, dist = knn(space, 3)
    assert idx[6, 0] == 2 and idx[2, 0] == 6 and dist[6, 0] < 1e-4  # the turned scan is its own place
    assert np.all(np.diff(dist[:, :3], axis=1) >= 0)  # best first
