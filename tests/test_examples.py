"""The scripts in examples/ run against a real (small) run made once with the CLI, and their answers check
out against the run's own tables, the ground truth and independent conventions."""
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
FAST = ["--epochs", "2", *SMALL_RUN_SETTINGS, "--quiet"]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def example(name: str, *args, timeout: float = 300) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, str(ROOT / "examples" / name), *map(str, args)], capture_output=True,
                            text=True, env=ENV, timeout=timeout)
    assert result.returncode == 0, f"{name} failed:\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(scope="module")
def run_dir(small_lidar_run) -> Path:
    return small_lidar_run


@pytest.fixture(scope="module")
def verified(run_dir) -> dict:
    edges = pq.read_table(run_dir / "export" / "edges.parquet").to_pydict()
    rows = [i for i, kind in enumerate(edges["kind"]) if kind == "verified"]
    assert rows, "the simulated drive revisits places: the run must have loop closures"
    return {name: [values[i] for i in rows] for name, values in edges.items()}


def se3(xyz, rotation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = xyz
    return pose


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@pytest.fixture(scope="module")
def drifting_odometry(run_dir, tmp_path_factory) -> tuple[Path, np.ndarray]:
    """The ground-truth steps with accumulated noise and a yaw bias, as a KITTI poses file."""
    truth = np.load(run_dir / "export" / "trajectory.npy")
    rng = np.random.default_rng(7)
    poses = [truth[0]]
    for k in range(len(truth) - 1):
        step = np.linalg.inv(truth[k]) @ truth[k + 1]
        # a yaw bias plus small roll / pitch noise (so Euler conventions are told apart downstream)
        noise = se3(rng.normal(0.0, 0.02, 3), rot_z(0.01 + rng.normal(0.0, 0.005))
                    @ rot_y(rng.normal(0.0, 0.002)) @ rot_x(rng.normal(0.0, 0.002)))
        poses.append(poses[-1] @ step @ noise)
    poses = np.stack(poses)
    path = tmp_path_factory.mktemp("odometry") / "odometry.txt"
    np.savetxt(path, poses[:, :3, :].reshape(len(poses), 12))
    return path, poses


def test_graph_loop_closures_match_the_edge_table(run_dir, verified, tmp_path):
    neighbours: dict[int, set[int]] = {}
    for a, b in zip(verified["src"], verified["dst"]):
        neighbours.setdefault(a, set()).add(b)
        neighbours.setdefault(b, set()).add(a)
    busiest = max(sorted(neighbours), key=lambda f: len(neighbours[f]))
    quiet = next(f for f in range(len(np.load(run_dir / "export" / "descriptors.npy"))) if f not in neighbours)
    for frame, args in ((busiest, []), (quiet, ["--frame", quiet])):
        out = tmp_path / f"closures_{frame}.json"
        example("graph_loop_closures.py", run_dir, *args, "--json", out)
        found = json.loads(out.read_text())
        assert found["frame"] == frame
        for library in ("networkx", "igraph"):
            assert [r["neighbour"] for r in found[library]] == sorted(neighbours.get(frame, ())), library
            assert all(r["kind"] == "verified" for r in found[library])
    scores = {(min(a, b), max(a, b)): s for a, b, s in zip(verified["src"], verified["dst"], verified["score"])}
    closures = json.loads((tmp_path / f"closures_{busiest}.json").read_text())["networkx"]
    for row in closures:
        key = (min(busiest, row["neighbour"]), max(busiest, row["neighbour"]))
        assert row["score"] == pytest.approx(scores[key], rel=1e-6)


def test_gtsam_optimise_reduces_the_trajectory_error(run_dir, drifting_odometry, tmp_path):
    from stages.evaluation.metrics import absolute_trajectory_error

    odometry_path, odometry = drifting_odometry
    out, summary_path = tmp_path / "corrected.txt", tmp_path / "ate.json"
    result = example("gtsam_optimise.py", run_dir, "--odometry", odometry_path, "--out", out,
                     "--odometry-sigma-m", 0.02, "--odometry-sigma-rad", 0.01, "--json", summary_path)
    assert "ATE before" in result.stdout
    summary = json.loads(summary_path.read_text())
    assert summary["loop_closures"] == len(verified_pairs(run_dir))
    assert summary["ate_after_m"] < 0.8 * summary["ate_before_m"], summary
    rows = np.loadtxt(out)
    assert rows.shape == (len(odometry), 12)
    corrected = np.tile(np.eye(4), (len(rows), 1, 1))
    corrected[:, :3, :] = rows.reshape(-1, 3, 4)
    truth = np.load(run_dir / "export" / "trajectory.npy")
    assert absolute_trajectory_error(corrected, truth) == pytest.approx(summary["ate_after_m"], abs=1e-6)
    np.testing.assert_allclose(corrected[0], odometry[0], atol=1e-5)  # the prior holds the first pose


def verified_pairs(run_dir: Path) -> list[tuple[int, int]]:
    edges = pq.read_table(run_dir / "export" / "edges.parquet").to_pydict()
    return [(a, b) for a, b, k in zip(edges["src"], edges["dst"], edges["kind"]) if k == "verified"]


def xyz_euler_pose(vector) -> np.ndarray:
    """DeepMapping2's reading of (x, y, z, roll, pitch, yaw): R = Rx(roll) Ry(pitch) Rz(yaw)."""
    x, y, z, roll, pitch, yaw = vector
    return se3([x, y, z], rot_x(roll) @ rot_y(pitch) @ rot_z(yaw))


def zyx_euler_pose(vector) -> np.ndarray:
    """The pipeline's export convention: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    x, y, z, roll, pitch, yaw = vector
    return se3([x, y, z], rot_z(yaw) @ rot_y(pitch) @ rot_x(roll))


def test_deepmapping2_folder(run_dir, sim_lidar, drifting_odometry, tmp_path):
    import open3d as o3d

    from stages.io.dataset import load_frame, open_dataset

    odometry_path, odometry = drifting_odometry
    out = tmp_path / "dm2"
    example("deepmapping2_folder.py", run_dir, out, "--init-poses", odometry_path)
    n = len(odometry)
    clouds = sorted((out / "pcd").glob("*.pcd"))
    assert [p.name for p in clouds] == [f"{i:06d}.pcd" for i in range(n)]
    spec = open_dataset(sim_lidar)
    for i in (0, n // 2, n - 1):
        points = np.asarray(o3d.io.read_point_cloud(str(clouds[i])).points)
        np.testing.assert_allclose(points, load_frame(spec, i)[:, :3], atol=1e-6)

    export = run_dir / "export" / "deepmapping2"
    group = np.load(out / "prior" / "group_matrix.npy")
    np.testing.assert_array_equal(group, np.load(export / "group_matrix.npy"))
    pairwise = np.load(out / "prior" / "pairwise_pose.npy")
    exported = np.load(export / "pairwise_pose.npy")
    assert pairwise.shape == exported.shape == (n, group.shape[1] - 1, 6)
    rows, cols = np.nonzero(np.abs(exported).sum(axis=2) > 0)
    assert len(rows), "no verified neighbour in the group matrix"
    for i, c in zip(rows, cols):  # the same transform, read in each tool's own convention
        np.testing.assert_allclose(xyz_euler_pose(pairwise[i, c]), zyx_euler_pose(exported[i, c]), atol=1e-5)

    init = np.load(out / "prior" / "init_pose.npy")
    assert init.shape == (n, 6)
    for k in (0, n // 3, n - 1):
        np.testing.assert_allclose(xyz_euler_pose(init[k]), odometry[k], atol=1e-4)
    gt = np.load(out / "pcd" / "gt_pose.npy")
    truth = np.load(run_dir / "export" / "trajectory.npy")
    np.testing.assert_allclose(xyz_euler_pose(gt[n - 1]), truth[n - 1], atol=1e-4)


def second_drive(sim_lidar: Path, out: Path, every: int = 3) -> Path:
    """Another pass through the same simulated town: every 3rd pose, 0.5 m to the side, new sensor noise."""
    from stages.io.dataset import open_dataset
    from stages.sim.render import render_lidar
    from stages.sim.world import build_world

    spec = open_dataset(sim_lidar)
    world = build_world(int(spec.sensor["seed"]), float(spec.sensor["world_extent_m"]))
    sideways = se3([0.0, 0.5, 0.0], np.eye(3))
    poses = spec.poses[::every] @ sideways
    (out / "scans").mkdir(parents=True)
    for k, pose in enumerate(poses):
        render_lidar(world, pose, seed=900_001 + k).astype("<f4").tofile(out / "scans" / f"{k:06d}.bin")
    np.savetxt(out / "poses.txt", poses[:, :3, :].reshape(len(poses), 12))
    return out


def test_embed_and_query_a_second_drive(run_dir, sim_lidar, tmp_path):
    other = second_drive(sim_lidar, tmp_path / "second")
    out = tmp_path / "query.json"
    result = example("embed_and_query.py", run_dir, other, "--top", 5, "--json", out)
    summary = json.loads(out.read_text())
    assert summary["queries"] == 40 and summary["database"] == 120
    top = np.array(summary["top"])
    assert top.shape == (40, 5) and top.min() >= 0 and top.max() < 120
    assert np.all(np.diff(np.array(summary["distance"]), axis=1) >= 0)
    assert summary["queries_with_ground_truth"] == 40
    # each query was taken half a metre from a database frame: a working model finds it
    assert summary["recall@1"] >= 0.6 and summary["recall@5"] >= summary["recall@1"], result.stdout


@pytest.mark.parametrize("script, args", [
    ("gtsam_optimise.py", ["--odometry", "{bad}", "--out", "{tmp}/corrected.txt"]),
    ("deepmapping2_folder.py", ["{tmp}/dm2", "--init-poses", "{bad}"]),
])
def test_a_bad_pose_file_is_a_one_line_error(run_dir, tmp_path, script, args):
    bad = tmp_path / "odometry.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1\n")  # line 2: 11 numbers
    argv = [a.format(bad=bad, tmp=tmp_path) for a in args]
    result = subprocess.run([sys.executable, str(ROOT / "examples" / script), str(run_dir), *argv],
                            capture_output=True, text=True, env=ENV, timeout=120)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in result.stderr, result.stderr
    assert f"{bad}:2" in lines[0] and "expected 12 numbers" in lines[0], lines[0]
