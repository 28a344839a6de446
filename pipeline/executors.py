"""Where parallel per-item work runs: local joblib processes, or a real dask.distributed cluster.

Both yield results in submission order so a stage can write each finished shard as soon as it lands.
Worker processes run one thread each (no oversubscription of the cores)."""
from __future__ import annotations

import logging
import os
import warnings
from typing import Any, Callable, Iterable, Iterator

from schemas.errors import PipelineError

log = logging.getLogger("tfvpr")
# A task that fails (a corrupt frame) stops the map; joblib then warns that it cancelled the other tasks,
# which is what we want and would add lines after the one-line error the user gets.
warnings.filterwarnings("ignore", message=r".*tasks which were still being processed by the workers have been cancelled",
                        category=UserWarning)
# The same stop can leave loky's resource tracker (a process of its own, which inherits the environment)
# cleaning up a semaphore at exit and saying so in two warnings after the error line (seen in 2 of ~4 full
# test runs under load); the cleanup is right, the lines are noise.
_QUIET_TRACKER = "ignore::UserWarning:joblib.externals.loky.backend.resource_tracker"
if _QUIET_TRACKER not in os.environ.get("PYTHONWARNINGS", ""):
    os.environ["PYTHONWARNINGS"] = ",".join(filter(None, [os.environ.get("PYTHONWARNINGS", ""), _QUIET_TRACKER]))

SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _single_threaded(fn: Callable, item: Any) -> Any:
    """Runs in a worker: pin torch/BLAS/open3d to one thread before the work."""
    import threadpoolctl

    with threadpoolctl.threadpool_limits(1):
        return fn(item)


class LocalExecutor:
    name = "local"

    def __init__(self, workers: int):
        self.workers = max(1, int(workers))

    def map(self, fn: Callable, items: Iterable) -> Iterator:
        items = list(items)
        if self.workers == 1 or len(items) <= 1:
            for item in items:  # same single-threaded numerics as in a worker: results match bit for bit
                yield _single_threaded(fn, item)
            return
        from joblib import Parallel, delayed, parallel_config

        with parallel_config(backend="loky", inner_max_num_threads=1):
            parallel = Parallel(n_jobs=min(self.workers, len(items)), return_as="generator")
            yield from parallel(delayed(_single_threaded)(fn, item) for item in items)

    def close(self) -> None:
        pass


class DaskExecutor:
    """A dask.distributed Client on `address`, or on a LocalCluster of `workers` processes when empty."""
    name = "dask"

    def __init__(self, address: str, workers: int, connect_timeout_s: float = 10.0):
        from dask.distributed import Client, LocalCluster

        self.cluster = None
        try:
            if address:
                self.client = Client(address, timeout=f"{connect_timeout_s}s")
            else:
                self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                            dashboard_address=None, env=SINGLE_THREAD_ENV)
                self.client = Client(self.cluster)
        except (OSError, TimeoutError) as exc:
            raise PipelineError(f"cannot reach the dask scheduler: {exc}", where=address or "LocalCluster") from None

    def map(self, fn: Callable, items: Iterable) -> Iterator:
        from dask.distributed import as_completed

        import functools

        items = list(items)
        futures = self.client.map(functools.partial(_single_threaded, fn), items, pure=False, retries=2)
        index = {f.key: i for i, f in enumerate(futures)}
        results: dict[int, Any] = {}
        next_out = 0
        try:
            for future in as_completed(futures):
                results[index[future.key]] = future.result()
                while next_out in results:
                    yield results.pop(next_out)
                    next_out += 1
        finally:
            for future in futures:
                future.release()

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def make_executor(kind: str, workers: int, scheduler: str = ""):
    if kind == "dask":
        return DaskExecutor(scheduler, workers)
    return LocalExecutor(workers)

