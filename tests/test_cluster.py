"""A real multi-process Dask cluster on loopback: `dask scheduler` + `dask worker --nworkers 2`, driven with
the documented command line (docs/scaling.md). The run must match a `--executor local` run, the work must
really land on both workers, and an unreachable scheduler must fail with one line and exit 2 within 60 s
(the client gives up after 10 s; the rest is the CLI starting, which takes 15-25 s on 2 busy cores)."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pyarrow.parquet as pq
import pytest

ROOT = Path(__file__).resolve().parents[1]
# small network, one epoch, small shards (so every stage has several tasks to spread over the workers)
SMALL = ["--epochs", "1", "--set", "ingest.lidar_points=128", "--set", "ingest.chunk_frames=32",
         "--set", "train.queries_per_batch=8", "--set", "net.out_dim=32", "--set", "net.clusters=4",
         "--set", "net.point_widths=[16,32]", "--set", "verify.shard_pairs=128",
         "--set", "expand.max_candidates_per_frame=5", "--quiet"]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def timed_cli(*args, timeout: float = 300) -> tuple[subprocess.CompletedProcess, float]:
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], capture_output=True,
                            text=True, cwd=ROOT, env=ENV, timeout=timeout)
    return result, time.monotonic() - start


def start_process(argv: list[str], log: Path) -> subprocess.Popen:
    # own session: the worker's nanny forks worker processes; stopping the group stops them all
    with open(log, "wb") as handle:
        return subprocess.Popen(argv, stdout=handle, stderr=subprocess.STDOUT, env=ENV, cwd=log.parent,
                                start_new_session=True)


def stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        except ProcessLookupError:
            pass
    try:  # children left behind by a process that exited first
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def dataset_without_poses(sim: Path, out: Path) -> Path:
    """The simulated frames without poses.txt: the usual case (no ground truth) and no evaluate stage."""
    out.mkdir()
    (out / "scans").symlink_to(sim / "scans", target_is_directory=True)
    (out / "dataset.toml").write_text((sim / "dataset.toml").read_text())
    return out


def worker_activity(dask_worker) -> tuple[int, list[str]]:
    """Runs on each worker: tasks executed and the task names seen (for the failure message)."""
    from distributed.utils import key_split

    names = {key_split(entry[0]) for entry in dask_worker.state.log if isinstance(entry[0], str)}
    return dask_worker.state.executed_count, sorted(names)


def log_tail(path: Path, lines: int = 15) -> str:
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.is_file() else ""


@pytest.fixture(scope="module")
def cluster_runs(sim_lidar, tmp_path_factory):
    from distributed import Client

    base = tmp_path_factory.mktemp("cluster")
    data = dataset_without_poses(sim_lidar, base / "data")
    address = f"tcp://127.0.0.1:{free_port()}"
    nobody = f"tcp://127.0.0.1:{free_port()}"  # a closed port: nothing listens there
    procs: list[subprocess.Popen] = []
    client = None
    pool = ThreadPoolExecutor(2)
    try:
        # The unreachable-scheduler run starts alone; once it has written config.toml it is only waiting for
        # the connection (timer-bound), and the heavy work may start beside it without slowing it down.
        unreachable = pool.submit(timed_cli, "run", data, "--out", base / "unreachable", *SMALL,
                                  "--executor", "dask", "--scheduler", nobody, timeout=120)
        deadline = time.monotonic() + 60
        while not (base / "unreachable" / "config.toml").is_file() and not unreachable.done() \
                and time.monotonic() < deadline:
            time.sleep(0.2)
        # the local reference run goes on while the cluster starts
        local = pool.submit(timed_cli, "run", data, "--out", base / "local", *SMALL,
                            "--executor", "local", "--set", "run.workers=2")
        procs.append(start_process([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1",
                                    "--port", address.rsplit(":", 1)[1], "--no-dashboard"], base / "scheduler.log"))
        procs.append(start_process([sys.executable, "-m", "dask", "worker", address, "--nthreads", "1",
                                    "--nworkers", "2", "--host", "127.0.0.1", "--no-dashboard",
                                    "--local-directory", str(base / "workers")], base / "workers.log"))
        client = Client(address, timeout="60s")
        try:
            client.wait_for_workers(2, timeout=90)
        except TimeoutError:
            pytest.fail("the two dask workers did not register:\n" + log_tail(base / "workers.log"))
        dask_result, dask_seconds = timed_cli("run", data, "--out", base / "dask", *SMALL,
                                              "--executor", "dask", "--scheduler", address)
        activity = client.run(worker_activity)
        yield {"base": base, "local": local.result(), "dask": (dask_result, dask_seconds),
               "unreachable": unreachable.result(), "activity": activity,
               "logs": log_tail(base / "scheduler.log") + "\n" + log_tail(base / "workers.log")}
    finally:
        if client is not None:
            client.close()
        for proc in reversed(procs):
            stop_process(proc)
        pool.shutdown(wait=True)


def entry(run_dir: Path, stage: str) -> Path:
    entries = [p.parent for p in (run_dir / "cache" / stage).glob("*/manifest.json")]
    assert len(entries) == 1, f"{stage}: expected one cache entry, found {entries}"
    return entries[0]


def test_both_runs_finish(cluster_runs):
    for name in ("local", "dask"):
        result, seconds = cluster_runs[name]
        assert result.returncode == 0, f"{name} run failed ({seconds:.0f} s):\n{result.stderr}\n{cluster_runs['logs']}"


def test_work_ran_on_both_workers(cluster_runs):
    activity = cluster_runs["activity"]
    assert len(activity) == 2, activity
    base = cluster_runs["base"]
    ingest_tasks = -(-120 // 32)
    calibrate_tasks = -(-json.loads((entry(base / "dask", "calibrate") / "manifest.json").read_text())
                        ["summary"]["temporal_pairs"] // 128)
    for address, (executed, names) in activity.items():
        assert executed > 0, f"worker {address} ran nothing: {activity}"
    # every ingest chunk, calibrate shard and at least one verify shard ran on the cluster
    assert sum(executed for executed, _ in activity.values()) >= ingest_tasks + calibrate_tasks + 1, activity


def file_digests(run_dir: Path) -> dict[str, dict[str, str]]:
    """node id -> {file: sha256} of every complete cache entry of a run."""
    out = {}
    for manifest in (run_dir / "cache").glob("*/*/manifest.json"):
        info = json.loads(manifest.read_text())
        out[info["node"]] = {name: meta["sha256"] for name, meta in info["files"].items()}
    return out


def test_every_stage_output_is_bitwise_identical(cluster_runs):
    base = cluster_runs["base"]
    local, remote = file_digests(base / "local"), file_digests(base / "dask")
    assert set(local) == set(remote) and {"ingest", "calibrate", "verify@1", "export"} <= set(local), \
        (sorted(local), sorted(remote))
    for node in local:
        differing = sorted(name for name in local[node] if local[node][name] != remote[node].get(name))
        if node == "report":  # the page shows each run's own stage times (its one wall-clock figure)
            differing = [name for name in differing if name not in ("report.html", "stage_times.png")]
        assert not differing and set(local[node]) == set(remote[node]), f"{node}: {differing} differ"


def test_edges_and_verified_pairs_match_the_local_run(cluster_runs):
    base = cluster_runs["base"]
    local = pq.read_table(base / "local" / "export" / "edges.parquet").to_pydict()
    remote = pq.read_table(base / "dask" / "export" / "edges.parquet").to_pydict()
    assert "verified" in local["kind"], "no verified edge: the comparison would not cover verification"
    for column in local:
        assert local[column] == remote[column], f"edges.parquet column {column} differs"
    decided = {name: pq.read_table(entry(base / name, "verify") / "verified.parquet",
                                   columns=["src", "dst", "accepted", "score", "reason"]).to_pydict()
               for name in ("local", "dask")}
    assert decided["local"] == decided["dask"]


def test_unreachable_scheduler_is_a_one_line_error(cluster_runs):
    result, seconds = cluster_runs["unreachable"]
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1 and lines[0].startswith("error:") and "dask scheduler" in lines[0], result.stderr
    assert seconds < 60, f"took {seconds:.1f} s to give up"
