"""The consistency stage (stages/consistency.py), its exports and the odometry the readers bring."""
from __future__ import annotations

import json
import logging
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

pytest.importorskip("gtsam")

from schemas.config import ConsistencyConfig  # noqa: E402
from schemas.errors import ConfigError  # noqa: E402
from stages import consistency, export  # noqa: E402
from stages.geometry.paircheck import CHECK_SCHEMA  # noqa: E402
from stages.geometry.posegraph import se2  # noqa: E402
from stages.io.formats import frames_schema  # noqa: E402
from stages.io.odometry import odometry_of  # noqa: E402
from stages.learning.labels import DECISIONS_SCHEMA, save_labels  # noqa: E402
from tests.test_posegraph import _inv, loop  # noqa: E402  (the same drifting-loop fixture data)


def fake_upstream(tmp: Path, gt: np.ndarray, rng, dataset_odometry: np.ndarray | None = None):
    """ingest / calibrate / merge folders as the stages write them, for a planar 2D-laser drive `gt`:
    drifting registrations of every pair up to 2 apart (1 -> 2 failed), 12 true closures, 4 false ones."""
    n = len(gt)
    frames_dir, calib, labels = tmp / "ingest", tmp / "calibrate", tmp / "merge"
    for d in (frames_dir, calib, labels):
        d.mkdir()
    pq.write_table(pa.table({"frame": np.arange(n), "source": [f"s{i}" for i in range(n)],
                             "run": np.zeros(n, np.int32), "timestamp": np.arange(n) * 0.1,
                             **{k: [None] * n for k in ("gt_x", "gt_y", "gt_z", "gt_yaw")}},
                            schema=frames_schema()), frames_dir / "frames.parquet")
    (frames_dir / "meta.json").write_text(json.dumps({"modality": "lidar"}))
    xyz = np.zeros((50, 3), np.float32)
    xyz[:, :2] = rng.normal(size=(50, 2))
    xyz.tofile(frames_dir / "verify_xyz.f32")  # all at z = 0: a 2D laser
    if dataset_odometry is not None:
        np.save(frames_dir / "odometry.npy", dataset_odometry)
    rows = {name: [] for name in CHECK_SCHEMA.names}
    for i in range(n - 1):
        for gap in (1, 2):
            if i + gap >= n:
                continue
            noise = se2(rng.normal(0, .02), rng.normal(0, .02), 0.004 * gap + rng.normal(0, .003))
            failed = (i, gap) == (1, 1)
            for name, value in (("src", i), ("dst", i + gap), ("ok", not failed), ("reason", ""), ("score", 0.9),
                                ("rmse", 0.1), ("inliers", -1), ("yaw", 0.0)):
                rows[name].append(value)
            rows["relative_pose"].append((np.eye(4) if failed else _inv(gt[i]) @ gt[i + gap] @ noise).reshape(16))
    pq.write_table(pa.table(rows, schema=CHECK_SCHEMA), calib / "temporal_checks.parquet")
    src = list(range(0, 150, 13)) + [10, 40, 70, 100]
    dst = [i + 80 for i in range(0, 150, 13)] + [50, 75, 140, 150]
    good = [True] * 12 + [False] * 4
    rel = [(_inv(gt[a]) @ gt[b] if ok else se2(0.2, 0.1, 0.05)).reshape(16) for a, b, ok in zip(src, dst, good)]
    k = len(src)
    columns = {"src": src, "dst": dst, "accepted": [True] * k, "score": [0.8] * k, "rmse": [0.1] * k,
               "inliers": [-1] * k, "threshold": [0.5] * k, "yaw": [0.0] * k, "feature_distance": [0.3] * k,
               "epoch": [1] * k, "reason": [""] * k, "relative_pose": rel}
    decisions = pa.table({f.name: pa.array(columns[f.name], f.type) if f.name in columns else pa.nulls(k, f.type)
                          for f in DECISIONS_SCHEMA}, schema=DECISIONS_SCHEMA)  # columns this test does not set: null
    empty = (np.zeros(n + 1, np.int64), np.zeros(0, np.int64))
    save_labels(labels, {"temporal": empty, "pos": empty, "nonneg": empty}, decisions)
    return {"frames": frames_dir, "calibration": calib, "labels": labels}, np.array(good)


def run_stage(tmp: Path, inputs: dict, **overrides) -> dict:
    out = tmp / "out"
    out.mkdir(exist_ok=True)
    conf = {"consistency": ConsistencyConfig(**overrides).model_dump()}
    return consistency.main(conf, inputs, out, SimpleNamespace(log=logging.getLogger("test")))


def test_stage_chains_registrations_and_rejects_false_closures(tmp_path):
    rng = np.random.default_rng(0)
    gt = loop(240)
    inputs, good = fake_upstream(tmp_path, gt, rng)
    summary = run_stage(tmp_path, inputs)
    assert summary["odometry"] == "registrations" and summary["dof"] == 3
    assert summary["frames_without_registration"] == 0  # 1 -> 2 failed, 0 -> 2 stood in
    verdict = pq.read_table(tmp_path / "out" / "closures.parquet")
    assert verdict.column("consistent").to_pylist() == good.tolist()
    odo, opt = np.load(tmp_path / "out" / "odometry.npy"), np.load(tmp_path / "out" / "optimized.npy")
    assert np.allclose(odo[0], np.eye(4)) and np.allclose(opt[0], np.eye(4), atol=1e-6)
    truth = _inv(gt[0])[None] @ gt
    err = lambda poses: np.linalg.norm(poses[:, :2, 3] - truth[:, :2, 3], axis=1).max()  # noqa: E731
    assert err(opt) < err(odo) / 3


def test_a_closure_to_a_frame_the_odometry_does_not_tie_is_not_consistent(tmp_path):
    rng = np.random.default_rng(0)
    inputs, good = fake_upstream(tmp_path, loop(240), rng)
    checks = pq.read_table(inputs["calibration"] / "temporal_checks.parquet")
    src, dst = checks.column("src").to_numpy(), checks.column("dst").to_numpy()
    # frame 39 loses every registration, and 40 its other one to an earlier frame: 39 floats alone
    failed = (src == 39) | (dst == 39) | ((src == 38) & (dst == 40))
    ok = checks.column("ok").to_numpy(zero_copy_only=False) & ~failed
    pq.write_table(checks.set_column(checks.schema.get_field_index("ok"), "ok", pa.array(ok)),
                   inputs["calibration"] / "temporal_checks.parquet")
    summary = run_stage(tmp_path, inputs)
    verdict = pq.read_table(tmp_path / "out" / "closures.parquet").to_pydict()
    floating = [k for k, (a, b) in enumerate(zip(verdict["src"], verdict["dst"])) if 39 in (a, b)]
    assert len(floating) == 1 and good[floating[0]]  # a true closure, but nothing can check it
    assert not verdict["consistent"][floating[0]] and summary["unchecked_floating_frame"] == 1
    others = [k for k in range(len(good)) if k not in floating]
    assert [verdict["consistent"][k] for k in others] == good[others].tolist()


def test_stage_prefers_the_dataset_odometry_and_refuses_a_missing_one(tmp_path):
    rng = np.random.default_rng(1)
    gt = loop(240)
    inputs, good = fake_upstream(tmp_path, gt, rng, dataset_odometry=se2(3, 4, 1.0)[None] @ gt)
    summary = run_stage(tmp_path, inputs)
    assert summary["odometry"] == "dataset"
    assert np.allclose(np.load(tmp_path / "out" / "odometry.npy"), _inv(gt[0])[None] @ gt)  # first frame = identity
    assert pq.read_table(tmp_path / "out" / "closures.parquet").column("consistent").to_pylist() == good.tolist()
    assert run_stage(tmp_path, inputs, odometry="registrations")["odometry"] == "registrations"
    # odometry that is the dataset's ground truth (a corrected CARMEN log) is no independent odometry: auto
    # takes the chained registrations; asked for by name, it is used (and warned about)
    np.save(inputs["frames"] / "poses.npy", gt)
    summary = run_stage(tmp_path, inputs)
    assert summary["odometry"] == "registrations" and summary["dataset_odometry_skipped"] == "equals the ground truth"
    named = run_stage(tmp_path, inputs, odometry="dataset")
    assert named["odometry"] == "dataset" and named["odometry_equals_ground_truth"]
    np.save(inputs["frames"] / "odometry.npy", gt @ se2(0.0, 0.0, 0.01))  # not the ground truth: used
    assert run_stage(tmp_path, inputs)["odometry"] == "dataset"
    (inputs["frames"] / "odometry.npy").unlink()
    with pytest.raises(ConfigError, match="no odometry"):
        run_stage(tmp_path, inputs, odometry="dataset")


def test_export_leaves_rejected_closures_out_of_g2o_and_deepmapping2_unless_kept(tmp_path):
    import gtsam

    n = 6
    frames = pa.table({"frame": np.arange(n), "source": [f"s{i}" for i in range(n)], "run": np.zeros(n, np.int32),
                       "timestamp": [None] * n, **{k: [None] * n for k in ("gt_x", "gt_y", "gt_z", "gt_yaw")}},
                      schema=frames_schema())
    from stages.io.formats import edges_schema

    pose = np.eye(4).reshape(16).tolist()
    columns = {"src": [0, 0, 1], "dst": [1, 4, 5], "kind": ["temporal", "verified", "verified"],
               "feature_distance": [0.1] * 3, "score": [None, 0.9, 0.8], "rmse": [None, 0.1, 0.1],
               "inliers": [None] * 3, "epoch": [None, 1, 1], "relative_pose": [None, pose, pose],
               "consistent": [None, True, False]}
    edges = pa.table({f.name: pa.array(columns[f.name], f.type) if f.name in columns else pa.nulls(3, f.type)
                      for f in edges_schema()}, schema=edges_schema())
    conf = {"export": {"information_scale": 100.0, "group_size": 4}, "temporal": {"window": 1},
            "consistency": {"keep_rejected": False}}
    for keep, expected in ((False, {(0, 4)}), (True, {(0, 4), (1, 5)})):
        out = tmp_path / str(keep)
        out.mkdir()
        conf["consistency"]["keep_rejected"] = keep
        export.write_formats(out, export.FORMATS, frames, edges, None, {"modality": "lidar"}, conf, "test")
        graph, _ = gtsam.readG2o(str(out / "loop_closures.g2o"), True)
        assert {tuple(graph.at(i).keys()) for i in range(graph.size())} == expected
        group = np.load(out / "deepmapping2" / "group_matrix.npy")
        assert (5 in group[1]) == keep
        assert pq.read_table(out / "edges.parquet").column("consistent").to_pylist() == [None, True, False]


def test_trajectory_files_read_back_in_evo(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    from stages.io.trajectory import frame_times, write_kitti, write_tum

    poses = se2(5, -2, 0.7)[None] @ loop(30, laps=1)
    poses[:, 2, 3] = np.linspace(0, 1, 30)
    write_kitti(tmp_path / "p.txt", poses)
    write_tum(tmp_path / "p.tum", poses, frame_times([0.5 * i for i in range(30)], 30))
    kitti = file_interface.read_kitti_poses_file(str(tmp_path / "p.txt"))
    tum = file_interface.read_tum_trajectory_file(str(tmp_path / "p.tum"))
    expected = _inv(poses[0])[None] @ poses
    assert np.allclose(np.stack(kitti.poses_se3), expected, atol=1e-6)
    assert np.allclose(np.stack(tum.poses_se3), expected, atol=1e-6)
    assert np.allclose(tum.timestamps, np.arange(30) * 0.5)
    assert np.array_equal(frame_times([0.0, None, 2.0], 3), [0.0, 1.0, 2.0])  # an unknown time: frame index


def test_small_run_exports_consistency_and_trajectories(small_lidar_run):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    export_dir = small_lidar_run / "export"
    edges = pq.read_table(export_dir / "edges.parquet")
    verified = pc.equal(edges.column("kind"), "verified").to_numpy(zero_copy_only=False)
    consistent = edges.column("consistent")
    assert consistent.is_null().to_numpy(zero_copy_only=False).tolist() == (~verified).tolist()
    n = pq.read_table(export_dir / "frames.parquet").num_rows
    for name in ("odometry", "optimized"):
        kitti = file_interface.read_kitti_poses_file(str(export_dir / f"poses_{name}.txt"))
        tum = file_interface.read_tum_trajectory_file(str(export_dir / f"poses_{name}.tum"))
        assert kitti.num_poses == tum.num_poses == n
        assert np.allclose(kitti.poses_se3[0], np.eye(4), atol=1e-6)
    summary = json.loads(next((small_lidar_run / "cache" / "consistency").glob("*/summary.json")).read_text())
    assert summary["dof"] == 6 and summary["closures"] == int(verified.sum())
    assert summary["consistent"] == int(np.sum(consistent.to_numpy(zero_copy_only=False)[verified].astype(bool)))
    metrics = json.loads((small_lidar_run / "report" / "metrics.json").read_text())  # evaluate reads them back
    assert metrics["trajectory"] == {"ate_odometry_m": summary["ate_odometry_m"],
                                     "ate_optimized_m": summary["ate_optimized_m"]}
    assert metrics["edges"]["verified, consistent"]["n_edges"] == summary["consistent"]


def test_carmen_and_generic_layouts_bring_their_odometry(tmp_path, shared_data):
    from stages.io.dataset import open_dataset

    log = shared_data / "carmen" / "fhw-corrected.log.gz"
    if not log.is_file():
        pytest.skip(f"{log} absent")
    spec = open_dataset(log)
    assert spec.odometry.shape == (len(spec.frames), 4, 4)
    # these corrected logs carry the corrected pose in the odometry fields too
    assert np.allclose(spec.odometry, spec.poses)

    root = tmp_path / "generic"
    (root / "scans").mkdir(parents=True)
    for i in range(3):
        np.save(root / "scans" / f"{i:03d}.npy", np.random.default_rng(i).normal(size=(20, 3)).astype(np.float32))
    odo = np.stack([se2(i, 0.5 * i, 0.1 * i) for i in range(3)])
    (root / "odometry.txt").write_text("".join(" ".join(map(str, p[:3].reshape(12))) + "\n" for p in odo))
    spec = open_dataset(root)
    assert np.allclose(spec.odometry, odo) and spec.poses is None and "odometry.txt" in spec.side_files
    (root / "odometry.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(Exception, match="1 poses for 3 frames"):
        open_dataset(root)


@pytest.mark.parametrize("overrides, planned", [([], True), (["consistency.enabled=false"], False),
                                                (["run.variant=\"sptm\""], False)])
def test_the_plan_has_a_consistency_node_before_export_when_closures_are_verified(overrides, planned):
    from pipeline.config import resolve_config
    from pipeline.plan import build_plan

    nodes = build_plan(resolve_config(overrides=overrides), [], "lidar", has_poses=False)
    ids = [node.id for node in nodes]
    export_node = nodes[ids.index("export")]
    assert ("consistency" in ids) == planned
    assert ("consistency" in export_node.deps) == planned
    if planned:
        node = nodes[ids.index("consistency")]
        last_merge = [i for i in ids if i.startswith("merge@")][-1]
        assert node.deps == {"frames": "ingest", "calibration": "calibrate", "labels": last_merge}
        assert ids.index("consistency") < ids.index("export")


def test_weak_lidar_registrations_are_no_odometry(tmp_path):
    """3D LiDAR: a registration below consistency.odometry_min_fitness (ICP's pose of a scan it barely
    overlaps, here turned by 171 degrees, as one was on kitti00:1500) does not turn the chained odometry;
    the frame with no other registration becomes a gap that repeats the previous pose."""
    n = 12
    frames_dir, calib = tmp_path / "ingest", tmp_path / "calibrate"
    frames_dir.mkdir(), calib.mkdir()
    (frames_dir / "meta.json").write_text(json.dumps({"modality": "lidar"}))
    xyz = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)  # a 3D cloud: z spread
    xyz.tofile(frames_dir / "verify_xyz.f32")
    step = se2(2.5, 0.0, 0.0)  # driving straight, 2.5 m a frame
    flipped = se2(2.4, 0.3, np.radians(171))
    rows = {name: [] for name in CHECK_SCHEMA.names}
    for i in range(n - 1):
        for gap in (1, 2):
            if i + gap >= n:
                continue
            weak = i + gap == 6  # every registration into frame 6 barely overlaps and is turned around
            rel = flipped if weak else np.linalg.matrix_power(step, gap)
            for name, value in (("src", i), ("dst", i + gap), ("ok", True), ("reason", ""),
                                ("score", 0.32 if weak else 0.85), ("rmse", 0.2), ("inliers", -1), ("yaw", 0.0)):
                rows[name].append(value)
            rows["relative_pose"].append(rel.reshape(16))
    pq.write_table(pa.table(rows, schema=CHECK_SCHEMA), calib / "temporal_checks.parquet")
    runs = np.zeros(n, np.int64)
    heading = lambda poses: np.degrees(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))  # noqa: E731
    poses, source, gaps = odometry_of("registrations", frames_dir, calib, runs, min_fitness=0.5)
    assert source == "registrations" and gaps.tolist() == [i == 6 for i in range(n)]
    assert np.abs(heading(poses)).max() < 1e-6
    assert np.allclose(poses[-1][:2, 3], [2.5 * (n - 2), 0.0])  # one step lost at the gap, none turned
    turned, _, gaps = odometry_of("registrations", frames_dir, calib, runs, min_fitness=0.0)
    assert not gaps.any() and np.abs(heading(turned)[6:]).min() > 90  # without the floor the chain turns
