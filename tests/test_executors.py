"""Executors: local joblib processes and a real dask LocalCluster give identical verification results;
a worker process that dies mid-stage does not lose the stage."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.executors import DaskExecutor, LocalExecutor
from schemas.errors import PipelineError


def _square(x):
    return x * x


def _die_once(item):
    """Kills its own worker process the first time it sees the marker missing."""
    value, marker = item
    if value == 3 and not Path(marker).exists():
        Path(marker).write_text("died")
        os._exit(1)
    return value * 10


def test_local_executor_keeps_order():
    assert list(LocalExecutor(2).map(_square, range(7))) == [x * x for x in range(7)]
    assert list(LocalExecutor(1).map(_square, [3])) == [9]


@pytest.fixture(scope="module")
def dask_cluster():
    executor = DaskExecutor("", workers=2)
    yield executor
    executor.close()


def test_dask_executor_keeps_order_and_survives_a_dying_worker(dask_cluster, tmp_path):
    assert list(dask_cluster.map(_square, range(9))) == [x * x for x in range(9)]
    marker = tmp_path / "died"
    out = list(dask_cluster.map(_die_once, [(i, str(marker)) for i in range(6)]))
    assert marker.exists()  # a worker really died
    assert out == [i * 10 for i in range(6)]


def test_verify_is_identical_under_local_and_dask(dask_cluster, small_lidar_run, sim_lidar, tmp_path):
    """The same candidate pairs through both executors give the same scores and poses, and the pairs both
    accept are true revisits with the right relative pose (two equally broken executors would agree too)."""
    from schemas.config import VerifyConfig
    from stages.geometry.paircheck import FrameStore, pairs_array, run_sharded
    from stages.geometry.se3 import invert_se3
    from stages.io.textfiles import read_pose_file
    from stages.verify import PAIR_RULES, accept_pairs

    run_dir = small_lidar_run
    ingest_entry = next(p.parent for p in (run_dir / "cache" / "ingest").glob("*/manifest.json"))
    store = FrameStore(ingest_entry)
    n = len(store.offsets) - 1
    poses = read_pose_file(sim_lidar / "poses.txt")
    xy = poses[:, :2, 3]
    gap = np.abs(np.arange(n)[:, None] - np.arange(n)[None, :])
    dist = np.linalg.norm(xy[:, None] - xy[None, :], axis=2)
    revisit_src, revisit_dst = np.nonzero(np.triu((dist < 2.0) & (gap > 30)))
    keep = np.random.default_rng(0).permutation(len(revisit_src))[:16]
    rows = np.arange(0, n - 40, 3)
    pairs = np.unique(np.concatenate([pairs_array(rows, rows + 37),  # arbitrary far pairs, mostly rejected
                                      pairs_array(revisit_src[keep], revisit_dst[keep])]), axis=0)
    cfg = {**VerifyConfig().model_dump(), "shard_pairs": 7}
    local = run_sharded(store, pairs, cfg, tmp_path / "local", LocalExecutor(2))
    dask = run_sharded(store, pairs, cfg, tmp_path / "dask", dask_cluster)
    assert local.num_rows == len(pairs)
    assert local.equals(dask)

    floors = VerifyConfig()  # the run's own verify settings and calibration, as the verify stage applies them
    eps = np.load(next((run_dir / "cache" / "calibrate").glob("*/eps.npy")))
    relative = np.array(local.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    accepted, _ = accept_pairs("lidar", local.column("ok").to_numpy(zero_copy_only=False),
                               local.column("score").to_numpy(zero_copy_only=False),
                               np.nan_to_num(local.column("rmse").to_numpy(zero_copy_only=False)),
                               np.linalg.norm(relative[:, :3, 3], axis=1),
                               PAIR_RULES[floors.eps_pair](eps[pairs[:, 0]], eps[pairs[:, 1]]),
                               min_fitness=floors.min_fitness, max_rmse=floors.max_rmse,
                               max_translation=floors.max_translation, min_inliers=floors.min_inliers)
    src, dst = local.column("src").to_numpy(), local.column("dst").to_numpy()
    assert accepted.sum() >= 5, local.to_pandas()[["src", "dst", "ok", "reason", "score"]]
    truth = invert_se3(poses[src]) @ poses[dst]
    for k in np.flatnonzero(accepted):
        assert dist[src[k], dst[k]] < 3.0, (src[k], dst[k], dist[src[k], dst[k]])
        assert np.linalg.norm(relative[k, :3, 3] - truth[k, :3, 3]) < 0.5, (src[k], dst[k])
        turn = np.arccos(np.clip((np.trace(relative[k, :3, :3].T @ truth[k, :3, :3]) - 1) / 2, -1, 1))
        assert np.degrees(turn) < 3.0, (src[k], dst[k], np.degrees(turn))


def test_unreachable_scheduler_is_a_clean_error():
    import time

    start = time.perf_counter()
    with pytest.raises(PipelineError, match="cannot reach the dask scheduler"):
        DaskExecutor("tcp://127.0.0.1:1", workers=1, connect_timeout_s=3)
    assert time.perf_counter() - start < 30
