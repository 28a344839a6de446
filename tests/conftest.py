"""Shared fixtures: small simulated datasets (made once per test session) and the real shared data."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "2")

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real sensor data not present at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def sim_lidar(tmp_path_factory) -> Path:
    """120 simulated LiDAR frames with revisits and ground-truth poses."""
    from stages.sim.dataset import simulate_dataset

    out = tmp_path_factory.mktemp("sim") / "lidar"
    simulate_dataset(out, "lidar", 120, seed=3)
    return out


@pytest.fixture(scope="session")
def sim_panorama(tmp_path_factory) -> Path:
    from stages.sim.dataset import simulate_dataset

    out = tmp_path_factory.mktemp("sim") / "panorama"
    simulate_dataset(out, "panorama", 80, seed=4, panorama_height=64, panorama_width=256)
    return out



@pytest.fixture(scope="session")
def lidar40(sim_lidar, tmp_path_factory) -> Path:
    """The first 40 frames of sim_lidar with their ground-truth poses (scans linked, never copied)."""
    data = tmp_path_factory.mktemp("lidar40") / "lidar40"
    (data / "scans").mkdir(parents=True)
    for src in sorted((sim_lidar / "scans").iterdir())[:40]:
        (data / "scans" / src.name).symlink_to(src)
    (data / "poses.txt").write_text("\n".join((sim_lidar / "poses.txt").read_text().splitlines()[:40]) + "\n")
    return data

# What keeps a test run of the simulated LiDAR small (every test module that runs the CLI on it uses these):
# 256 points per scan, 200 null pairs instead of 1,000 (the LiDAR null's calibrate time), small batches.
SMALL_RUN_SETTINGS = ["--set", "ingest.lidar_points=256", "--set", "verify.null_pairs=200",
                      "--set", "train.queries_per_batch=8"]
# The small LiDAR run most modules read (never modify): two epochs so some loop closures get verified.
SMALL_LIDAR_ARGS = ["--epochs", "2", *SMALL_RUN_SETTINGS, "--quiet", "--set", "run.torch_threads=1"]


@pytest.fixture(scope="session")
def small_lidar_run(sim_lidar, tmp_path_factory) -> Path:
    """RUN dir of `tfvpr-pipeline run sim_lidar` with SMALL_LIDAR_ARGS, made once per test session."""
    import subprocess
    import sys

    run_dir = tmp_path_factory.getbasetemp() / "shared-runs" / "lidar-small"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(sim_lidar), "--out", str(run_dir),
                             *SMALL_LIDAR_ARGS], capture_output=True, text=True, cwd=ROOT, env=env, timeout=900)
    assert result.returncode == 0, result.stderr
    return run_dir
