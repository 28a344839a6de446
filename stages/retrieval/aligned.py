"""Shift-aligned re-ranking of the learned descriptor's shortlist.

The Fourier-pooled descriptor keeps each channel's azimuth spectrum magnitude and drops the phases: which
channel fires in which direction relative to the others is lost, so scans of different places with the same
mix of features look alike. The re-ranker compares the whole feature maps at the best relative turn,
1 - max over circular shifts s of <F_q, roll(F_c, s)> with both maps L2-normalised -- Scan Context's
column-shift comparison, on the network's learned features. It stays exactly invariant to a turn by whole
feature columns. Correlation at every shift at once: the inverse FFT of the product of the azimuth spectra.
Only the first `frequencies` terms are kept (the maps low-passed around the azimuth): memory per frame is
rows x channels x frequencies complex numbers."""
from __future__ import annotations

import numpy as np

from stages.retrieval.neighbours import in_pair_chunks


def aligned_spectrum(features: np.ndarray, frequencies: int) -> np.ndarray:
    """(B, C, H, W) feature maps -> (B, C * H, F) complex64 azimuth spectra, low-passed to the first F terms
    and scaled so that each low-passed map has unit L2 norm (a frame then has distance 0 to itself)."""
    maps = np.asarray(features, dtype=np.float32)
    maps = maps.reshape(maps.shape[0], -1, maps.shape[-1])
    spectra = np.fft.rfft(maps, axis=2)[:, :, :max(1, int(frequencies))]
    low = np.fft.irfft(spectra, n=maps.shape[-1], axis=2)
    norms = np.linalg.norm(low.reshape(len(low), -1), axis=1)[:, None, None]
    return np.divide(spectra, norms, out=np.zeros_like(spectra), where=norms > 0).astype(np.complex64)


class AlignedFeatureDistance:
    """1 - max over azimuth shifts of the normalised feature-map correlation, for arrays of pairs; in [0, 2],
    0 for a frame and any whole-column turn of it (full spectrum)."""

    def __init__(self, spectra: np.ndarray, width: int, chunk: int = 1024):  # 1024 pairs: ~16 MB gathered at a time
        self.spectra = np.asarray(spectra, dtype=np.complex64)
        if self.spectra.ndim != 3:
            raise ValueError(f"spectra must be (N, rows, frequencies), got {self.spectra.shape}")
        self.width = int(width)
        self.chunk = chunk

    def __call__(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return in_pair_chunks(rows, cols, self.chunk, self._distance)

    def _distance(self, q: np.ndarray, c: np.ndarray) -> np.ndarray:
        candidates = self.spectra[c]
        np.conjugate(candidates, out=candidates)
        similarity = np.fft.irfft((self.spectra[q] * candidates).sum(axis=1), n=self.width, axis=1)
        return 1.0 - similarity.max(axis=1)
