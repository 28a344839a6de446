"""ROS bags as datasets: the same real scans read from a folder and from every bag format give the same
ingest outputs byte for byte; thinning by odometry; the topic in the cache key; the CLI (`run --topic`,
`inspect`, bad logs: one line, exit 2); a whole run on a real CARMEN log written as a bag."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

pytest.importorskip("rosbags")

from pipeline.executors import LocalExecutor  # noqa: E402
from pipeline.plan import StageEnv  # noqa: E402
from schemas.config import IngestConfig, PipelineConfig  # noqa: E402
from stages import ingest  # noqa: E402
from stages.io.dataset import input_manifest, open_dataset  # noqa: E402
from tests.bagfiles import KINDS, BagWriter, bare_mcap, kitti_clouds, write_kitti_bag  # noqa: E402
from tests.test_rosbag import _flaser, _write_carmen_bag  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=timeout)


def _ingest(spec, out: Path, workers: int) -> Path:
    out.mkdir(parents=True)
    env = StageEnv(dataset=spec, seed=0, variant="tfvpr", device="cpu", progress=lambda it, total, desc: it,
                   executor_factory=lambda: LocalExecutor(workers))
    ingest.main({"ingest": {**IngestConfig().model_dump(), "chunk_frames": 2}}, {}, out, env)
    return out


@pytest.fixture(scope="module")
def kitti_logs(shared_data, tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("kitti-logs")
    scans = tmp / "folder" / "scans"
    scans.mkdir(parents=True)
    for p in sorted((shared_data / "kitti00_scans").glob("*.bin")):
        (scans / p.name).symlink_to(p)  # read in place
    clouds = kitti_clouds(shared_data / "kitti00_scans")
    logs = {"folder": tmp / "folder"}
    for kind in KINDS:
        logs[kind] = write_kitti_bag(tmp / ("drive.bag" if kind == "ros1" else f"drive-{kind}"), kind, clouds)
    logs["bare-mcap"] = bare_mcap(write_kitti_bag(tmp / "bare", "mcap", clouds))
    return logs


def test_ingest_outputs_byte_identical_across_formats(kitti_logs, tmp_path):
    outs = {}
    for name, path in kitti_logs.items():  # two worker processes: each reads its chunks through its own cursor
        outs[name] = _ingest(open_dataset(path), tmp_path / name, workers=2)
    ref = outs["folder"]
    files = sorted(p.name for p in ref.iterdir() if p.is_file() and p.name not in ("meta.json", "frames.parquet"))
    assert {"net_input.npy", "scan_context.npy", "verify_xyz.f32", "verify_normals.f32"} <= set(files)
    ref_frames = pq.read_table(ref / "frames.parquet")
    for name, out in outs.items():
        assert sorted(p.name for p in out.iterdir() if p.is_file()) == sorted(files + ["meta.json", "frames.parquet"])
        for f in files:
            assert (out / f).read_bytes() == (ref / f).read_bytes(), (name, f)
        frames = pq.read_table(out / "frames.parquet")
        assert frames.drop(["source", "timestamp"]).equals(ref_frames.drop(["source", "timestamp"]))
        if name != "folder":
            log = kitti_logs[name].name
            assert frames["source"].to_pylist() == [f"{log}#/velodyne_points#{k}" for k in range(6)]
            assert np.allclose(np.diff(frames["timestamp"].to_numpy()), 0.1)
            assert json.loads((out / "meta.json").read_text())["layout"] == "rosbag"


def test_manifest_covers_files_and_topic(kitti_logs):
    spec = open_dataset(kitti_logs["sqlite3"])
    names = [name for name, _, _ in input_manifest(spec)]
    assert names == ["drive-sqlite3/drive-sqlite3.db3", "drive-sqlite3/metadata.yaml",
                     "drive-sqlite3#topic=/velodyne_points#odometry="]
    with pytest.raises(Exception, match="apply to ROS bags only"):
        open_dataset(kitti_logs["folder"], topic="/velodyne_points")


@pytest.fixture(scope="module")
def carmen_bag(shared_data, tmp_path_factory) -> Path:
    scans = _flaser(shared_data / "carmen" / "fhw-corrected.log.gz", 160)
    path = tmp_path_factory.mktemp("carmen") / "fhw.bag"
    _write_carmen_bag(path, "ros1", scans)
    with BagWriter(path.with_name("fhw-two.bag"), "ros1") as w:  # the same scans on two topics
        for ranges, (x, y, th), stamp in scans:
            t = int(round(stamp * 1e9))
            for topic in ("/scan", "/scan_front"):
                w.write(topic, "sensor_msgs/msg/LaserScan", t, w.laserscan(ranges, t, -math.pi / 2,
                                                                        math.pi / (len(ranges) - 1), 0.0, 50.0))
            w.write("/odom", "nav_msgs/msg/Odometry", t, w.odometry(x, y, th, t))
    return path


def test_thinning_by_odometry_and_topic_in_the_key(carmen_bag):
    from pipeline.job import open_plan
    from pipeline.runner import compute_keys
    from stages.io.spacing import thin_indices, turn_degrees

    def plan(**ingest_keys):
        conf = PipelineConfig.model_validate({"ingest": ingest_keys})
        return open_plan(carmen_bag if "topic" not in ingest_keys else carmen_bag.with_name("fhw-two.bag"), conf)

    full, _ = plan(min_spacing=0.0)
    thinned, _ = plan()  # the defaults: ingest.min_spacing, ingest.min_turn
    ing = PipelineConfig().ingest
    want = thin_indices(np.zeros(len(full.frames)), full.timestamps, full.odometry[:, :3, 3], ing.min_spacing, 0.0,
                        full.odometry[:, :3, :3], ing.min_turn)
    assert 0 < len(thinned.frames) == len(want) < len(full.frames)
    assert [r.source for r in thinned.frames] == [full.frames[i].source for i in want]
    assert np.array_equal(thinned.odometry, full.odometry[want]) and thinned.poses is None
    steps = np.linalg.norm(np.diff(thinned.odometry[:, :2, 3], axis=0), axis=1)
    turns = [turn_degrees(a, b) for a, b in zip(thinned.odometry[:-1, :3, :3], thinned.odometry[1:, :3, :3])]
    assert ((steps >= ing.min_spacing) | (np.array(turns) >= ing.min_turn)).all()
    by_distance, _ = plan(min_turn=0.0)
    assert len(by_distance.frames) <= len(thinned.frames)
    steps = np.linalg.norm(np.diff(by_distance.odometry[:, :2, 3], axis=0), axis=1)
    assert steps.min() >= ing.min_spacing
    _, nodes_a = plan(topic="/scan")
    _, nodes_b = plan(topic="/scan_front")
    assert compute_keys(nodes_a)["ingest"] != compute_keys(nodes_b)["ingest"]


def test_cli_topic_choice_inspect_and_bad_logs(carmen_bag, tmp_path):
    two = carmen_bag.with_name("fhw-two.bag")
    result = _cli("run", two, "--out", tmp_path / "r", "--quiet")
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "several sensor topics; choose one with --topic" in result.stderr
    assert "/scan (sensor_msgs/msg/LaserScan, 160 messages); /scan_front" in result.stderr
    result = _cli("run", two, "--topic", "/nope", "--out", tmp_path / "r", "--quiet")
    assert result.returncode == 2 and "no topic '/nope' in the log" in result.stderr
    cut = tmp_path / "cut.bag"
    cut.write_bytes(carmen_bag.read_bytes()[: carmen_bag.stat().st_size // 2])
    result = _cli("run", cut, "--out", tmp_path / "r", "--quiet")
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        f"error: {cut}: ROS 1 bag is truncated or its index is damaged (`rosbag reindex` can rebuild it)"]
    result = _cli("inspect", carmen_bag)
    assert result.returncode == 0, result.stderr
    lines = {line.split()[0]: line.split() for line in result.stdout.splitlines()[1:]}
    assert lines["/scan"][1:3] == ["sensor_msgs/msg/LaserScan", "160"] and lines["/scan"][-2:] == ["lidar", "frames"]
    assert lines["/odom"][-1] == "odometry" and lines["/diagnostics"][-1] == "-"
    assert _cli("inspect", tmp_path).returncode == 2


def test_whole_run_on_a_real_laser_log_bag(carmen_bag, tmp_path):
    run = tmp_path / "run"
    result = _cli("run", carmen_bag, "--out", run, "--epochs", "1", "--quiet", "--set", "ingest.lidar_points=256",
                  "--set", "train.queries_per_batch=8", "--set", "run.torch_threads=1",
                  "--set", "verify.planar_null_pairs=600")  # the bag's layout is under test, not the null's tail
    assert result.returncode == 0, result.stderr
    frames = pq.read_table(run / "export" / "frames.parquet")
    sources = frames["source"].to_pylist()
    from stages.io.bagstream import open_log
    from stages.io.spacing import thin_indices

    odo = open_log(carmen_bag).odometry
    ing = PipelineConfig().ingest  # the default thinning
    kept = thin_indices(np.zeros(len(odo)), None, odo[:, :3, 3], ing.min_spacing, 0.0, odo[:, :3, :3], ing.min_turn)
    assert len(kept) < 160 and sources == [f"fhw.bag#/scan#{k}" for k in kept]
    assert frames["gt_x"].null_count == len(sources)  # odometry is not ground truth
    odometry = np.load(next((run / "cache" / "ingest").glob("*/odometry.npy")))
    assert odometry.shape == (len(sources), 4, 4)
    edges = pq.read_table(run / "export" / "edges.parquet")
    assert "temporal" in set(edges["kind"].to_pylist())
    assert json.loads((run / "run.json").read_text())["dataset"] == str(carmen_bag.resolve())
    status = _cli("status", run)
    assert status.returncode == 0 and "missing" not in status.stdout and "stale" not in status.stdout, status.stdout
    two = carmen_bag.with_name("fhw-two.bag")  # the trained model on another log, one of its two topics
    assert _cli("embed", run / "model", two, "--out", tmp_path / "d.npy").returncode == 2
    result = _cli("embed", run / "model", two, "--topic", "/scan_front", "--out", tmp_path / "d.npy")
    assert result.returncode == 0, result.stderr
    assert np.load(tmp_path / "d.npy").shape[0] == 160  # every message: embed does not thin
