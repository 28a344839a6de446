"""Shared helpers of the benchmark scripts: run the CLI while sampling peak memory, machine facts."""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


def machine() -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cores": len(os.sched_getaffinity(0)), "cpu": cpu, "memory_gb": round(psutil.virtual_memory().total / 2**30, 1),
            "date": time.strftime("%Y-%m-%d"), "python": platform.python_version(),
            "load_avg_1min": round(os.getloadavg()[0], 2)}


class PeakMemory:
    """Samples RSS of a process and its children every 50 ms: peak of the main process, peak of the tree."""

    def __init__(self, pid: int):
        self.proc = psutil.Process(pid)
        self.peak_main = 0
        self.peak_tree = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            try:
                main = self.proc.memory_info().rss
                tree = main + sum(c.memory_info().rss for c in self.proc.children(recursive=True))
            except psutil.Error:
                break
            self.peak_main = max(self.peak_main, main)
            self.peak_tree = max(self.peak_tree, tree)
            time.sleep(0.05)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def run_cli(*args, log: Path | None = None) -> dict:
    """Run `tfvpr-pipeline ARGS` in a subprocess; wall seconds, peak RSS (MB) and the machine (with its load)
    at the start of this run, so every result row names the conditions it was measured under."""
    at_start = machine()
    cmd = [sys.executable, "-m", "pipeline.cli", *map(str, args)]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    start = time.perf_counter()
    with open(log or os.devnull, "w") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
        with PeakMemory(proc.pid) as peak:
            code = proc.wait()
    if code != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed with exit {code} (log: {log})")
    return {"seconds": round(time.perf_counter() - start, 2), "peak_rss_mb": round(peak.peak_main / 2**20, 1),
            "peak_rss_tree_mb": round(peak.peak_tree / 2**20, 1), "machine": at_start}


def stage_seconds(run_dir: Path) -> dict[str, float]:
    """Seconds per stage (per-epoch stages summed) from the cache manifests of a run."""
    out: dict[str, float] = {}
    for manifest in run_dir.glob("cache/*/*/manifest.json"):
        info = json.loads(manifest.read_text())
        out[info["stage"]] = round(out.get(info["stage"], 0.0) + info["seconds"], 2)
    return out


def stage_summaries(run_dir: Path, stage: str) -> list[dict]:
    rows = []
    for manifest in run_dir.glob(f"cache/{stage}/*/manifest.json"):
        info = json.loads(manifest.read_text())
        rows.append({"epoch": info["epoch"], **info["summary"]})
    return sorted(rows, key=lambda r: (r["epoch"] or 0))


def cache_entry(run_dir: Path, stage: str) -> Path:
    """The stage's cache folder of the run's last epoch, the newest of them (a cache can hold entries of
    earlier settings)."""
    entries = []
    for manifest in run_dir.glob(f"cache/{stage}/*/manifest.json"):
        info = json.loads(manifest.read_text())
        entries.append((info.get("epoch") or 0, info["created"], manifest.parent))
    return max(entries)[2]


def ground_truth_poses(run_dir: Path):
    """(N,4,4) ground-truth poses of a run's frames (export/frames.parquet gt_x, gt_y, gt_z, gt_yaw), or None
    when the dataset had none."""
    import numpy as np
    import pyarrow.parquet as pq

    frames = pq.read_table(run_dir / "export" / "frames.parquet")
    if frames.column("gt_x").null_count == frames.num_rows:
        return None
    column = {c: frames.column(c).to_numpy(zero_copy_only=False) for c in ("gt_x", "gt_y", "gt_z", "gt_yaw")}
    poses = np.tile(np.eye(4), (frames.num_rows, 1, 1))
    c, s = np.cos(column["gt_yaw"]), np.sin(column["gt_yaw"])
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    poses[:, :3, 3] = np.stack([column["gt_x"], column["gt_y"], column["gt_z"]], 1)
    return poses


def save(name: str, data: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({"machine": machine(), **data}, indent=2))
    return path
