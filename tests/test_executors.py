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


def test_verify_is_identical_under_local_and_dask(dask_cluster, small_lidar_run, tmp_path):
    """The same candidate pairs through both executors give the same scores and poses."""
    from stages.geometry.paircheck import FrameStore, pairs_array, run_sharded

    run_dir = small_lidar_run
    ingest_entry = next(p.parent for p in (run_dir / "cache" / "ingest").glob("*/manifest.json"))
    store = FrameStore(ingest_entry)
    n = len(store.offsets) - 1
    rows = np.arange(0, n - 40, 3)
    pairs = pairs_array(rows, rows + 37)  # arbitrary far pairs, mostly rejected, some revisits
    cfg = {"max_correspondence": 1.0, "icp_iterations": 30, "min_points": 50, "ratio": 0.8,
           "ransac_threshold_deg": 1.0, "ransac_iterations": 500, "shard_pairs": 7}
    local = run_sharded(store, pairs, cfg, tmp_path / "local", LocalExecutor(2))
    dask = run_sharded(store, pairs, cfg, tmp_path / "dask", dask_cluster)
    assert local.num_rows == len(pairs)
    assert local.equals(dask)


def test_unreachable_scheduler_is_a_clean_error():
    import time

    start = time.perf_counter()
    with pytest.raises(PipelineError, match="cannot reach the dask scheduler"):
        DaskExecutor("tcp://127.0.0.1:1", workers=1, connect_timeout_s=3)
    assert time.perf_counter() - start < 30
