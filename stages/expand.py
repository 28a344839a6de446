"""Expand: the epoch's embedding (made by train, or describe for a baseline), faiss top-k, candidates under tau_i."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stages.learning.labels import load_labels
from stages.retrieval.neighbours import feature_candidates

VERSION = 1
SECTIONS = ("expand",)

CANDIDATES_SCHEMA = pa.schema([("src", pa.int64()), ("dst", pa.int64()), ("feature_distance", pa.float32())])


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    cfg = conf["expand"]
    from stages.describe import load_descriptors

    descriptors = load_descriptors(inputs["model"])
    sets, decisions = load_labels(inputs["labels"])
    n = len(descriptors)
    decided = (decisions.column("src").to_numpy() * n + decisions.column("dst").to_numpy()).astype(np.int64)
    found = feature_candidates(descriptors, sets["temporal"], sets["nonneg"], top_k=cfg["top_k"],
                               tau_rule=cfg["tau_rule"], max_per_frame=cfg["max_candidates_per_frame"],
                               exclude_codes=decided, exact_max_frames=cfg["exact_max_frames"],
                               chunk=cfg["chunk_frames"], progress=env.progress)
    table = pa.table({k: found[k] for k in ("src", "dst", "feature_distance")}, schema=CANDIDATES_SCHEMA)
    pq.write_table(table, out / "candidates.parquet")
    np.save(out / "tau.npy", found["tau"])
    return {"candidates": table.num_rows, "brute_force_pairs": n * (n - 1) // 2}
