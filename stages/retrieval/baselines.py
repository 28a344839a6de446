"""Training-free place descriptors, the peers of the learned network.

- Scan Context (Kim & Kim, IROS 2018) for LiDAR and 2D laser: the ring key (rotation invariant) is what
  faiss searches; a shortlist is re-ranked by the column-shift distance, computed here for many pairs at
  once with an FFT along the sectors (the same numbers as scancontext.scan_context_distances).
- VLAD (Jegou et al., CVPR 2010) for panoramas over the ORB features ingest keeps for verification, with a
  vocabulary learned by k-means on the sequence itself, power + intra normalisation and PCA.
"""
from __future__ import annotations

import numpy as np

from stages.retrieval.neighbours import in_pair_chunks


# --------------------------------------------------------------------------- Scan Context
class ShiftDistance:
    """Column-shift Scan Context distance between frames of one sequence, for arrays of pairs.

    For a query grid A and a candidate grid B (rings x sectors): 1 - (sum over columns occupied in both
    of the column cosine) / (number of such columns), minimised over circular shifts of B; 1.0 when no
    column is occupied in both at any shift."""

    def __init__(self, grids: np.ndarray, chunk: int = 8192):
        grids = np.asarray(grids, dtype=np.float64)
        if grids.ndim != 3:
            raise ValueError(f"grids must be (N, rings, sectors), got {grids.shape}")
        self.sectors = grids.shape[2]
        norms = np.linalg.norm(grids, axis=1)  # (N, sectors): one norm per column
        unit = np.divide(grids, norms[:, None, :], out=np.zeros_like(grids), where=norms[:, None, :] > 0)
        # cross-correlation along the sectors = product of spectra: O(rings * sectors) per pair, not sectors^2
        self._unit = np.fft.rfft(unit, axis=2).astype(np.complex64)
        self._occupied = np.fft.rfft((norms > 0).astype(np.float64), axis=1).astype(np.complex64)
        self.chunk = chunk

    def __call__(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return in_pair_chunks(rows, cols, self.chunk, self._distance)

    def _distance(self, q: np.ndarray, c: np.ndarray) -> np.ndarray:
        similarity = np.fft.irfft((self._unit[q] * np.conj(self._unit[c])).sum(axis=1), n=self.sectors, axis=1)
        shared = np.rint(np.fft.irfft(self._occupied[q] * np.conj(self._occupied[c]), n=self.sectors, axis=1))
        return np.where(shared > 0, 1.0 - similarity / np.maximum(shared, 1), 1.0).min(axis=1)


def scan_context_keys(grids: np.ndarray) -> np.ndarray:
    """(N, rings) float32 ring keys (scancontext.ring_key of each grid), the vectors faiss searches."""
    return np.asarray(grids, dtype=np.float32).mean(axis=2)


# --------------------------------------------------------------------------- VLAD
def orb_bits(descriptors: np.ndarray) -> np.ndarray:
    """(M, 32) uint8 ORB descriptors -> (M, 256) float32 bits, so k-means and residuals work in R^256."""
    return np.unpackbits(np.asarray(descriptors, dtype=np.uint8), axis=1).astype(np.float32)


def learn_vocabulary(features: np.ndarray, clusters: int, iterations: int, seed: int) -> np.ndarray:
    """(clusters, D) float32 k-means centroids (faiss) of the sampled features."""
    import faiss

    x = np.ascontiguousarray(features, dtype=np.float32)
    if len(x) < clusters:
        raise ValueError(f"{len(x)} features cannot make a vocabulary of {clusters} words")
    kmeans = faiss.Kmeans(x.shape[1], clusters, niter=iterations, seed=seed, verbose=False,
                          max_points_per_centroid=max(256, -(-len(x) // clusters)))
    kmeans.train(x)
    return np.ascontiguousarray(kmeans.centroids, dtype=np.float32)


def vlad(features: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """(clusters * D,) float32 VLAD of one frame: residual sums per word, signed square root, per-word
    L2 (intra-normalisation, against bursty words), then global L2. A frame without features is zeros."""
    k, dim = vocabulary.shape
    out = np.zeros((k, dim), dtype=np.float64)
    x = np.asarray(features, dtype=np.float64)
    if len(x):
        # nearest word by squared distance; ||c||^2 - 2 x.c ranks the same as ||x - c||^2
        word = np.argmin((vocabulary.astype(np.float64) ** 2).sum(axis=1)[None, :] - 2.0 * x @ vocabulary.T, axis=1)
        np.add.at(out, word, x - vocabulary[word])
    out = np.sign(out) * np.sqrt(np.abs(out))
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    out = np.divide(out, norms, out=np.zeros_like(out), where=norms > 0).reshape(-1)
    total = np.linalg.norm(out)
    return (out / total if total > 0 else out).astype(np.float32)


def learn_pca(vectors: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(mean (D,), components (d, D)) of the vectors, d = min(dim, samples - 1, D), by SVD."""
    x = np.asarray(vectors, dtype=np.float64)
    mean = x.mean(axis=0)
    d = int(max(1, min(dim, len(x) - 1, x.shape[1])))
    _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
    return mean.astype(np.float32), vt[:d].astype(np.float32)


def project(vectors: np.ndarray, mean: np.ndarray, components: np.ndarray) -> np.ndarray:
    """PCA projection, then L2 normalisation (the descriptor lives on the unit sphere like the network's)."""
    y = (np.asarray(vectors, dtype=np.float32) - mean) @ components.T
    norms = np.linalg.norm(y, axis=1, keepdims=True)
    return np.divide(y, norms, out=np.zeros_like(y), where=norms > 0).astype(np.float32)
