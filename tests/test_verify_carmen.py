"""Verification on real 2D laser logs: the ingest -> calibrate -> verify stages, run on the CARMEN logs in
../shared/data, accept true revisits and reject false pairs, both made from the logs' corrected poses
(which the stages never read). Skipped when the real data is absent."""
from __future__ import annotations

import logging
import math
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

LOGS = ("fhw", "csail")  # an office floor and a building's corridors, indoor, 180-degree scans
PAIRS_PER_KIND = 120


def _env(spec=None):
    return SimpleNamespace(executor=SimpleNamespace(map=lambda fn, items: [fn(x) for x in items]),
                           progress=lambda it, total=None, desc="": it, log=logging.getLogger("test_verify_carmen"),
                           dataset=spec, epoch=1, elapsed=lambda: 1.0)


def _pairs(poses: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """True: at most 1 m apart and more than 50 frames apart; false: at least 5 m apart (any heading)."""
    xy = poses[:, :2, 3]
    n = len(xy)
    i, j = np.triu_indices(n, k=51)
    dist = np.linalg.norm(xy[i] - xy[j], axis=1)
    true = np.flatnonzero(dist <= 1.0)
    false = np.flatnonzero(dist >= 5.0)
    true = rng.choice(true, min(PAIRS_PER_KIND, len(true)), replace=False)
    false = rng.choice(false, PAIRS_PER_KIND, replace=False)
    pick = np.concatenate([true, false])
    return np.stack([i[pick], j[pick]], axis=1), np.arange(len(pick)) < len(true)


@pytest.mark.parametrize("name", LOGS)
def test_verification_rejects_false_pairs_on_a_real_log(shared_data, tmp_path, name):
    from schemas.config import PipelineConfig
    from stages import calibrate, ingest, verify
    from stages.geometry.se3 import invert_se3
    from stages.io.dataset import open_dataset

    spec = open_dataset(shared_data / "carmen" / f"{name}-corrected.log.gz")
    conf = PipelineConfig().model_dump()
    frames, cal, ver = tmp_path / "frames", tmp_path / "calibrate", tmp_path / "verify"
    for folder in (frames, cal, ver):
        folder.mkdir()
    ingest.main(conf, {}, frames, _env(spec))
    calibrate.main(conf, {"frames": frames}, cal, _env())
    poses = np.load(frames / "poses.npy")  # the corrected poses of the frames ingest kept (after thinning)
    pairs, is_true = _pairs(poses, np.random.default_rng(5))
    assert is_true.sum() >= 60, f"{name}: only {is_true.sum()} true revisit pairs"
    pq.write_table(pa.table({"src": pairs[:, 0], "dst": pairs[:, 1],
                             "feature_distance": np.zeros(len(pairs), np.float32)}), tmp_path / "candidates.parquet")
    verify.main(conf, {"frames": frames, "candidates": tmp_path, "calibration": cal}, ver, _env())
    table = pq.read_table(ver / "verified.parquet")
    accepted = table.column("accepted").to_numpy(zero_copy_only=False)
    relative = np.array(table.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    truth = invert_se3(poses[pairs[:, 0]]) @ poses[pairs[:, 1]]
    offset = np.linalg.norm(relative[:, :2, 3] - truth[:, :2, 3], axis=1)
    turn = np.abs(np.degrees([math.atan2(r[1, 0], r[0, 0]) - math.atan2(t[1, 0], t[0, 0])
                              for r, t in zip(relative, truth)]))
    turn = np.minimum(turn % 360, 360 - turn % 360)
    figures = (f"{name}: accepted {accepted[is_true].sum()} of {is_true.sum()} true, "
               f"{accepted[~is_true].sum()} of {(~is_true).sum()} false")
    assert accepted[~is_true].mean() <= 0.02, figures
    print(figures)
    assert accepted.sum() >= 10 and accepted[is_true].sum() / accepted.sum() >= 0.95, figures
    good_pose = (offset < 0.5) & (turn < 5.0)  # the corrected poses are a SLAM result, not survey truth
    assert good_pose[accepted & is_true].mean() >= 0.7, (figures, offset[accepted & is_true], turn[accepted & is_true])
