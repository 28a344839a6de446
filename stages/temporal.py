"""Temporal labels: P_i = {j : 0 < |i-j| <= n}, negatives N_i = {j : |i-j| > k*n}, within one run.

The supervised variant (an upper bound, not the method) takes positives from ground-truth poses instead."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from schemas.errors import DatasetError
from stages.learning.labels import csr_join, empty_decisions, radius_csr, save_labels, window_csr

VERSION = 1
SECTIONS = ("temporal",)


def check_length(n_frames: int, window: int, negative_factor: float, where) -> None:
    need = int(math.floor(window * negative_factor)) + 2  # at least one negative beyond the k*n zone
    if n_frames < need:
        raise DatasetError(f"sequence of {n_frames} frames is shorter than the temporal windows need "
                           f"(window n={window}, factor k={negative_factor}: at least {need} frames)", where=where)


def temporal_sets(runs: np.ndarray, window: int, negative_factor: float) -> dict:
    temporal = window_csr(runs, window)
    nonneg = window_csr(runs, int(math.floor(window * negative_factor)))
    return {"temporal": temporal, "pos": temporal, "nonneg": nonneg}


def supervised_sets(runs: np.ndarray, positions: np.ndarray, window: int, negative_factor: float,
                    positive_radius: float, negative_radius: float) -> dict:
    sets = temporal_sets(runs, window, negative_factor)
    pos = radius_csr(positions, positive_radius)
    sets["pos"] = pos
    sets["nonneg"] = csr_join(sets["nonneg"], radius_csr(positions, negative_radius))
    return sets


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    cfg = conf["temporal"]
    frames = pq.read_table(inputs["frames"] / "frames.parquet", columns=["run"])
    runs = frames.column("run").to_numpy().astype(np.int64)
    check_length(len(runs), cfg["window"], cfg["negative_factor"], env.dataset_root)
    if cfg["source"] == "ground_truth":
        poses_path = inputs["frames"] / "poses.npy"
        if not poses_path.is_file():
            raise DatasetError("the supervised variant needs ground-truth poses and this dataset has none",
                               where=env.dataset_root)
        positions = np.load(poses_path)[:, :3, 3]
        sets = supervised_sets(runs, positions, cfg["window"], cfg["negative_factor"],
                               cfg["positive_radius"], cfg["negative_radius"])
    else:
        sets = temporal_sets(runs, cfg["window"], cfg["negative_factor"])
    save_labels(out, sets, empty_decisions())
    with_pos = int((np.diff(sets["pos"][0]) > 0).sum())
    return {"frames": len(runs), "positive_pairs": int(len(sets["pos"][1]) // 2), "queries_with_positives": with_pos}
