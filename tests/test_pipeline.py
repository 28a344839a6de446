"""End to end through the real CLI: run, rerun (all reused), status, --force, bad input, the lock."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from tests.conftest import SMALL_RUN_SETTINGS

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--epochs", "2", *SMALL_RUN_SETTINGS, "--set", "run.torch_threads=1", "--quiet"]


def cli(*args, cwd=None, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd or ROOT, env=env, timeout=timeout)


@pytest.fixture(scope="module")
def lidar_run(sim_lidar, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "lidar"
    result = cli("run", sim_lidar, "--out", run_dir, *FAST)
    assert result.returncode == 0, result.stderr
    return run_dir


def test_run_writes_every_export(lidar_run):
    export = lidar_run / "export"
    for name in ("edges.parquet", "frames.parquet", "graph.graphml", "descriptors.npy", "loop_closures.g2o",
                 "deepmapping2/group_matrix.npy", "deepmapping2/pairwise_pose.npy"):
        assert (export / name).is_file(), name
    frames = pq.read_table(export / "frames.parquet")
    assert frames.num_rows == 120
    desc = np.load(export / "descriptors.npy")
    assert desc.shape[0] == 120 and desc.dtype == np.float32
    edges = pq.read_table(export / "edges.parquet").to_pydict()
    assert all(s < d for s, d in zip(edges["src"], edges["dst"]))
    assert "temporal" in set(edges["kind"])
    assert (lidar_run / "model" / "network.json").is_file()
    metrics = json.loads((lidar_run / "report" / "metrics.json").read_text())
    # floors a broken pipeline misses: verification that accepts look-alikes loses precision, one that
    # accepts nothing (or an expand that proposes nothing) loses the revisits the graph covers
    verified = metrics["edges"]["verified"]
    assert verified["n_edges"] >= 8 and verified["precision"] >= 0.9, verified
    assert metrics["revisit_coverage"]["verified"]["share"] >= 0.1, metrics["revisit_coverage"]
    assert [e["epoch"] for e in metrics["per_epoch"]] == [1, 2]
    assert 0 <= metrics["final"]["recall@1"] <= metrics["final"]["recall@5"] <= metrics["final"]["recall@10"] <= 1
    assert (lidar_run / "report" / "report.html").stat().st_size > 10_000
    info = json.loads((lidar_run / "run.json").read_text())
    assert info["seed"] == 0 and "torch" in info["versions"] and info["config"]["run"]["epochs"] == 2
    # what ingest measured of the scans is recorded (3D LiDAR: the facts; 2D laser adds the derived settings)
    assert info["sensor_settings"]["planar"] is False and info["sensor_settings"]["median_range"] > 1.0
    assert "settings from the data" in (lidar_run / "report" / "report.html").read_text(encoding="utf-8")
    assert (lidar_run / "config.toml").is_file()
    # 3D LiDAR, verify.threshold_rule = null: one fitness threshold for the sequence, from the mirror null
    calibration = next((lidar_run / "cache" / "calibrate").glob("*/null_thresholds.json")).parent
    threshold = json.loads((calibration / "null_thresholds.json").read_text())["score"]
    null = np.load(calibration / "null_scores.npy")
    assert len(null) >= 20 and 0.5 <= threshold <= 1.0 and (null > threshold).mean() <= 0.01
    assert np.allclose(np.load(calibration / "eps.npy"), threshold)


def test_rerun_reuses_every_stage_and_status_says_done(lidar_run, sim_lidar):
    result = cli("run", sim_lidar, "--out", lidar_run, *FAST[:-1])
    assert result.returncode == 0, result.stderr
    lines = [l for l in result.stderr.splitlines() if "reused" in l or "ran in" in l]
    assert lines and all("reused" in l for l in lines), result.stderr
    status = cli("status", lidar_run)
    assert status.returncode == 0
    assert all(" done " in line for line in status.stdout.strip().splitlines()), status.stdout


def test_changed_parameter_reruns_only_downstream(lidar_run, sim_lidar, tmp_path):
    args = [a for a in FAST if a != "--quiet"]
    result = cli("run", sim_lidar, "--out", lidar_run, *args, "--set", "evaluate.radius=4.0")
    assert result.returncode == 0, result.stderr
    ran = [l.split()[0] for l in result.stderr.splitlines() if "ran in" in l]
    assert ran == ["evaluate", "report"], result.stderr  # the report shows evaluate's metrics
    status = cli("status", lidar_run)
    rows = {line.split()[0]: line.split()[1] for line in status.stdout.strip().splitlines()}
    assert rows["evaluate"] == "done" and set(rows.values()) == {"done"}, status.stdout


def test_export_command_rewrites_one_format(lidar_run):
    g2o = lidar_run / "export" / "loop_closures.g2o"
    before = g2o.read_text()
    assert "EDGE_SE3:QUAT" in before
    g2o.unlink()  # the rewrite must write the file, not find the old one in place
    result = cli("export", lidar_run, "--format", "g2o")
    assert result.returncode == 0, result.stderr
    assert g2o.read_text() == before


def test_embed_a_sequence_with_the_saved_model(lidar_run, sim_lidar, tmp_path):
    out = tmp_path / "desc.npy"
    result = cli("embed", lidar_run / "model", sim_lidar, "--out", out)
    assert result.returncode == 0, result.stderr
    desc = np.load(out)
    final = np.load(lidar_run / "export" / "descriptors.npy")
    assert desc.shape == final.shape
    assert np.allclose(desc, final, atol=1e-4)  # same preprocessing, same weights


def one_line_error(result, *needles):
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    assert "Traceback" not in result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_bad_inputs_are_one_line_errors(tmp_path, sim_lidar):
    one_line_error(cli("run", tmp_path / "absent", "--out", tmp_path / "r1"), "absent")
    empty = tmp_path / "empty"
    empty.mkdir()
    one_line_error(cli("run", empty, "--out", tmp_path / "r2"), "empty")
    one_line_error(cli("run", sim_lidar, "--out", tmp_path / "r3", "--set", "train.margn=1"), "margin")
    one_line_error(cli("run", sim_lidar, "--out", tmp_path / "r4", "--set", "train.margin=0"), "train.margin")
    one_line_error(cli("run", sim_lidar, "--out", tmp_path / "r5", "--epochs", "0"), "run.epochs")
    one_line_error(cli("run", sim_lidar, "--out", tmp_path / "r6", "--set", "train.queries_per_batch=1000"),
                   "queries_per_batch")
    one_line_error(cli("run", sim_lidar, "--out", tmp_path / "r7", "--set", "temporal.window=100"), "shorter")
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r3").exists()


def test_supervised_needs_poses(tmp_path, sim_lidar):
    bare = tmp_path / "noposes"
    (bare / "scans").mkdir(parents=True)
    for src in sorted((sim_lidar / "scans").iterdir())[:40]:
        (bare / "scans" / src.name).symlink_to(src)
    one_line_error(cli("run", bare, "--out", tmp_path / "r", "--variant", "supervised"), "poses")


def test_a_corrupt_frame_stops_or_is_skipped(tmp_path, sim_lidar):
    data = tmp_path / "corrupt"
    (data / "scans").mkdir(parents=True)
    for src in sorted((sim_lidar / "scans").iterdir())[:40]:
        (data / "scans" / src.name).symlink_to(src)
    (data / "scans" / "000007.bin").unlink()
    (data / "scans" / "000007.bin").write_bytes(b"\0" * 17)
    one_line_error(cli("run", data, "--out", tmp_path / "r", "--quiet"), "000007.bin")
    result = cli("run", data, "--out", tmp_path / "r", "--set", "ingest.on_bad_frame=skip", *FAST)
    assert result.returncode == 0, result.stderr
    dropped = json.loads((tmp_path / "r" / "ingest" / "dropped_frames.json").read_text())
    assert [d["source"] for d in dropped] == ["scans/000007.bin"]
    assert pq.read_table(tmp_path / "r" / "export" / "frames.parquet").num_rows == 39


def _corrupt(kind: str) -> tuple[str, bytes]:
    """A frame file whose content its decoder must refuse: (name, bytes)."""
    return {"pcd": ("000007.pcd", b"# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                                  b"WIDTH 10\nHEIGHT 1\nPOINTS 10\nDATA binary\n" + b"\0" * 12),
            "ply": ("000007.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 10\n"
                                  b"property float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 12),
            "npy": ("000007.npy", b"\x93NUMPY garbage that is no header"),
            "png": ("000007.png", b"\x89PNG\r\n\x1a\n" + b"\0" * 40)}[kind]


@pytest.mark.parametrize("kind", ["pcd", "ply", "npy", "png"])
def test_a_corrupt_frame_of_any_format_is_one_line_from_a_worker(tmp_path, sim_lidar, sim_panorama, kind):
    """Decoded in an ingest worker process (several chunks, two workers), reported as one line naming it."""
    source, folder, suffix = (sim_panorama, "images", ".png") if kind == "png" else (sim_lidar, "scans", ".bin")
    data = tmp_path / "data"
    (data / folder).mkdir(parents=True)
    for src in sorted((source / folder).glob(f"*{suffix}"))[:30]:
        if src.stem != "000007":
            (data / folder / src.name).symlink_to(src)
    name, content = _corrupt(kind)
    (data / folder / name).write_bytes(content)
    result = cli("run", data, "--out", tmp_path / "r", "--quiet", "--set", "ingest.chunk_frames=4",
                 "--set", "run.workers=2")
    one_line_error(result, name)
    assert not (tmp_path / "r" / "export").exists()


def test_lock_refuses_a_second_run(tmp_path, sim_lidar):
    run_dir = tmp_path / "locked"
    run_dir.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (run_dir / "lock").write_text(json.dumps({"pid": holder.pid, "host": os.uname().nodename}))
        result = cli("run", sim_lidar, "--out", run_dir, "--quiet")
        assert result.returncode == 3 and "another run" in result.stderr and "Traceback" not in result.stderr
    finally:
        holder.kill()
        holder.wait()


def test_version_and_config():
    assert cli("--version").stdout.startswith("tfvpr-pipeline ")
    assert cli("config").stdout == (ROOT / "pipeline.toml").read_text()
