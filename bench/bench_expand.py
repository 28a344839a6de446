"""Expansion (faiss top-k + tau + candidates) time and memory for random descriptors at N = 10k, 100k."""
from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import save  # noqa: E402
from stages.retrieval.neighbours import feature_candidates  # noqa: E402
from stages.temporal import temporal_sets  # noqa: E402


def one(n: int, dim: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    # a smooth random walk in descriptor space, so temporal neighbours are close as in real sequences
    steps = rng.normal(scale=0.05, size=(n, dim)).astype(np.float32)
    desc = np.cumsum(steps, axis=0)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    sets = temporal_sets(np.zeros(n, dtype=np.int64), 5, 2)
    rss_before = psutil.Process().memory_info().rss
    start = time.perf_counter()
    found = feature_candidates(desc, sets["temporal"], sets["nonneg"], top_k=20, tau_rule="max", max_per_frame=5)
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"frames": n, "dim": dim, "seconds": round(seconds, 2), "candidates": int(len(found["src"])),
            "index": "flat (exact)" if n <= 50_000 else "HNSW (M=32, efSearch 64)",
            "descriptors_mb": round(desc.nbytes / 2**20, 1), "rss_before_mb": round(rss_before / 2**20, 1),
            "peak_rss_mb": round(peak, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--dim", type=int, default=256)
    args = parser.parse_args()
    rows = []
    for n in args.sizes:
        rows.append(one(n, args.dim))
        print(rows[-1], flush=True)
    print(save("expand", {"runs": rows}))


if __name__ == "__main__":
    main()
