"""Export formats round-trip through the real readers: pyarrow, networkx, igraph, gtsam."""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from schemas.errors import PipelineError
from stages.geometry.se3 import invert_se3, rotation_to_quaternion, se3_to_xyzrpy, xyzrpy_to_se3
from stages.io.atomic import atomic_write
from stages.io.formats import (edges_schema, frames_schema, read_table, read_table_metadata, write_deepmapping2,
                               write_g2o, write_graphml, write_table)


def random_poses(rng, n):
    params = np.column_stack([rng.normal(scale=5, size=(n, 3)),
                              rng.uniform(-1.2, 1.2, size=(n, 2)), rng.uniform(-3, 3, size=n)])
    return xyzrpy_to_se3(params), params


def sample_tables():
    rng = np.random.default_rng(0)
    T, _ = random_poses(rng, 1)
    frames = pa.table({
        "frame": pa.array([0, 1, 2], pa.int64()),
        "source": ["000000.bin", "000001.bin", "000002.bin"],
        "run": pa.array([0, 0, 1], pa.int32()),
        "timestamp": pa.array([0.0, 0.1, None], pa.float64()),
        "gt_x": pa.array([1.0, 2.0, None]), "gt_y": pa.array([0.5, 0.5, None]),
        "gt_z": pa.array([0.0, 0.0, None]), "gt_yaw": pa.array([0.1, -3.0, None]),
    }, schema=frames_schema())
    edges = pa.table({
        "src": pa.array([0, 1, 0], pa.int64()),
        "dst": pa.array([1, 2, 2], pa.int64()),
        "kind": ["temporal", "temporal", "verified"],
        "feature_distance": pa.array([None, 0.3, 0.25], pa.float32()),
        "score": pa.array([None, None, 0.9], pa.float32()),
        "rmse": pa.array([None, None, 0.05], pa.float32()),
        "inliers": pa.array([None, None, 120], pa.int32()),
        "epoch": pa.array([None, None, 2], pa.int32()),
        "relative_pose": pa.array([None, None, T[0].ravel().tolist()], pa.list_(pa.float64(), 16)),
        "consistent": pa.array([None, None, True], pa.bool_()),
        "proposed_by": pa.array([None, None, "both"], pa.string()),
    }, schema=edges_schema())
    return frames, edges, T[0]


# --------------------------------------------------------------------------- SE(3)
def test_xyzrpy_round_trip_and_convention():
    rng = np.random.default_rng(1)
    T, params = random_poses(rng, 100)
    np.testing.assert_allclose(se3_to_xyzrpy(T), params, atol=1e-10)
    np.testing.assert_allclose(xyzrpy_to_se3(se3_to_xyzrpy(T)), T, atol=1e-10)
    # pure yaw +90 deg maps x onto y (turning left), and GT yaw = atan2(R10, R00)
    R = xyzrpy_to_se3(np.array([0, 0, 0, 0, 0, math.pi / 2]))[:3, :3]
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # ZYX order: R = Rz(yaw) Ry(pitch) Rx(roll)
    r, p, y = 0.3, -0.5, 1.1
    Rx = xyzrpy_to_se3([0, 0, 0, r, 0, 0])[:3, :3]
    Ry = xyzrpy_to_se3([0, 0, 0, 0, p, 0])[:3, :3]
    Rz = xyzrpy_to_se3([0, 0, 0, 0, 0, y])[:3, :3]
    np.testing.assert_allclose(xyzrpy_to_se3([0, 0, 0, r, p, y])[:3, :3], Rz @ Ry @ Rx, atol=1e-12)
    np.testing.assert_allclose(invert_se3(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-10)


def test_quaternions_match_gtsam_for_all_branches():
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(2)
    T, _ = random_poses(rng, 50)
    # near-180-degree rotations exercise the non-trace branches
    flips = xyzrpy_to_se3(np.array([[0, 0, 0, math.pi, 0, 0], [0, 0, 0, 0, 0, math.pi],
                                    [0, 0, 0, 0, math.pi / 2, math.pi], [0, 0, 0, 3.1, 0.01, 0]]))
    R = np.concatenate([T, flips])[:, :3, :3]
    q = rotation_to_quaternion(R)
    for Ri, qi in zip(R, q):
        g = gtsam.Rot3(Ri).toQuaternion()
        ref = np.array([g.x(), g.y(), g.z(), g.w()])
        assert min(np.abs(qi - ref).max(), np.abs(qi + ref).max()) < 1e-9


# --------------------------------------------------------------------------- Parquet
def test_parquet_round_trip_with_metadata(tmp_path):
    frames, edges, T = sample_tables()
    path = tmp_path / "export" / "edges.parquet"
    write_table(path, edges, {"pipeline_version": "0.1", "radius": "10.0"})
    assert path.is_file() and not list(path.parent.glob(".*tmp"))
    back = read_table(path, edges_schema())
    assert back.schema.equals(edges_schema(), check_metadata=False)
    assert back.column("kind").to_pylist() == ["temporal", "temporal", "verified"]
    assert back.column("relative_pose")[0].as_py() is None
    np.testing.assert_allclose(np.array(back.column("relative_pose")[2].as_py()).reshape(4, 4), T)
    meta = read_table_metadata(path)
    assert meta["pipeline_version"] == "0.1" and meta["radius"] == "10.0"
    write_table(tmp_path / "frames.parquet", frames, {})
    assert read_table(tmp_path / "frames.parquet", frames_schema()).num_rows == 3


def test_read_table_rejects_incompatible_files(tmp_path):
    frames, edges, _ = sample_tables()
    wrong = tmp_path / "edges.parquet"
    pq.write_table(edges.drop_columns(["kind"]).append_column(
        "kind", pa.array([1, 2, 3], pa.int32())), wrong)
    with pytest.raises(PipelineError) as err:
        read_table(wrong, edges_schema())
    assert "edges.parquet" in str(err.value) and "kind" in str(err.value)
    with pytest.raises(PipelineError, match="missing column 'gt_yaw'"):
        write_table(tmp_path / "f.parquet", frames.drop_columns(["gt_yaw"]), {})
        read_table(tmp_path / "f.parquet", frames_schema())
    garbage = tmp_path / "garbage.parquet"
    garbage.write_bytes(b"not parquet at all")
    with pytest.raises(PipelineError, match="garbage.parquet"):
        read_table(garbage, edges_schema())
    with pytest.raises(PipelineError, match="not found"):
        read_table(tmp_path / "absent.parquet", edges_schema())
    # a null in a non-nullable column
    loose = pa.schema([f.with_nullable(True) for f in frames_schema()])
    pq.write_table(frames.cast(loose).set_column(0, "frame", pa.array([0, None, 2], pa.int64())),
                   tmp_path / "nulls.parquet")
    with pytest.raises(PipelineError, match="'frame' has nulls"):
        read_table(tmp_path / "nulls.parquet", frames_schema())


def test_write_table_leaves_old_file_when_writing_fails(tmp_path):
    _, edges, _ = sample_tables()
    path = tmp_path / "edges.parquet"
    write_table(path, edges, {"try": "1"})

    def crash_midway(tmp):
        tmp.write_bytes(b"PAR1 half a file")
        raise KeyboardInterrupt  # a kill while writing

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, crash_midway)

    def disk_full(tmp):
        tmp.write_bytes(b"PAR1")
        raise OSError(28, "No space left on device")

    with pytest.raises(PipelineError, match="No space left"):
        atomic_write(path, disk_full)
    assert read_table_metadata(path)["try"] == "1"
    assert [p.name for p in tmp_path.iterdir()] == ["edges.parquet"]  # no temp files left


# --------------------------------------------------------------------------- GraphML
def test_graphml_loads_in_networkx_and_igraph(tmp_path):
    import igraph
    import networkx as nx

    frames, edges, T = sample_tables()
    path = tmp_path / "graph.graphml"
    write_graphml(path, frames, edges)

    g = nx.read_graphml(path, node_type=int)
    assert sorted(g.nodes) == [0, 1, 2]
    assert g.nodes[0]["source"] == "000000.bin" and g.nodes[2]["run"] == 1
    assert g.nodes[1]["gt_yaw"] == pytest.approx(-3.0)
    assert "gt_x" not in g.nodes[2] and "timestamp" not in g.nodes[2]  # unknown: omitted
    assert g.number_of_edges() == 3
    verified = g.edges[0, 2]
    expected = se3_to_xyzrpy(T)
    for name, value in zip(("x", "y", "z", "roll", "pitch", "yaw"), expected):
        assert verified[name] == pytest.approx(value, abs=1e-12)
    assert verified["kind"] == "verified" and verified["inliers"] == 120 and verified["epoch"] == 2
    assert verified["score"] == pytest.approx(0.9, rel=1e-6)
    assert "score" not in g.edges[0, 1] and "x" not in g.edges[0, 1]

    ig = igraph.Graph.Read_GraphML(str(path))
    assert ig.vcount() == 3 and ig.ecount() == 3
    assert ig.vs["source"] == ["000000.bin", "000001.bin", "000002.bin"]
    kinds = sorted(ig.es["kind"])
    assert kinds == ["temporal", "temporal", "verified"]
    e = ig.es.find(kind="verified")
    assert e["yaw"] == pytest.approx(expected[5]) and e["inliers"] == 120
    assert {ig.vs[e.source]["id"], ig.vs[e.target]["id"]} == {"0", "2"}


def test_graphml_keeps_parallel_edges_of_different_kinds(tmp_path):
    import networkx as nx

    frames, edges, _ = sample_tables()
    both = pa.concat_tables([edges, edges.slice(2, 1).set_column(
        2, edges_schema().field("kind"), pa.array(["retrieved"]))])
    write_graphml(tmp_path / "g.graphml", frames, both)
    g = nx.read_graphml(tmp_path / "g.graphml", node_type=int)
    assert g.is_multigraph() and g.number_of_edges(0, 2) == 2
    assert sorted(d["kind"] for d in g.get_edge_data(0, 2).values()) == ["retrieved", "verified"]


# --------------------------------------------------------------------------- g2o
def test_g2o_loads_in_gtsam_with_matching_values(tmp_path):
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(3)
    poses, _ = random_poses(rng, 5)
    pairs = np.array([[0, 1], [1, 2], [3, 4], [0, 4]])
    transforms = np.linalg.inv(poses[pairs[:, 0]]) @ poses[pairs[:, 1]]
    weights = np.array([1.0, 2.0, 0.5, 4.0])
    # translation 100, rotation 400: tells apart g2o's (t, r) from gtsam's (r, t) ordering
    info = np.diag([100.0, 100.0, 100.0, 400.0, 400.0, 400.0])
    path = tmp_path / "loops.g2o"
    write_g2o(path, pairs, transforms, weights, poses, information=info)

    graph, values = gtsam.readG2o(str(path), True)
    assert values.size() == 5 and graph.size() == 4
    for vid in range(5):
        np.testing.assert_allclose(values.atPose3(vid).matrix(), poses[vid], atol=1e-9)
    for e in range(4):
        factor = graph.at(e)
        assert list(factor.keys()) == pairs[e].tolist()
        np.testing.assert_allclose(factor.measured().matrix(), transforms[e], atol=1e-9)
        sigmas = factor.noiseModel().sigmas()
        np.testing.assert_allclose(sigmas[:3], 1 / np.sqrt(400 * weights[e]), rtol=1e-6)  # rot
        np.testing.assert_allclose(sigmas[3:], 1 / np.sqrt(100 * weights[e]), rtol=1e-6)  # trans
    # the written graph is consistent: optimising from the written poses leaves them in place
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(poses[0]),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    assert graph.error(result) < 1e-12


def test_g2o_edges_only_and_line_format(tmp_path):
    path = tmp_path / "e.g2o"
    write_g2o(path, np.array([[2, 7]]), np.eye(4)[None], np.array([3.0]), None)
    lines = path.read_text().splitlines()
    assert len(lines) == 1
    fields = lines[0].split()
    assert fields[:3] == ["EDGE_SE3:QUAT", "2", "7"] and len(fields) == 3 + 7 + 21
    info = np.array(fields[10:], dtype=float)
    # upper triangle of 3 * I6, row by row: diagonal at offsets 0, 6, 11, 15, 18, 20
    assert info[[0, 6, 11, 15, 18, 20]].tolist() == [3.0] * 6 and info.sum() == 18.0


# --------------------------------------------------------------------------- DeepMapping2
def test_deepmapping2_groups_and_relative_poses(tmp_path):
    rng = np.random.default_rng(4)
    T, _ = random_poses(rng, 2)
    # frame 0 verified with 9 (best) and 5; frame 9 also with 3
    pairs = np.array([[0, 9], [0, 5], [3, 9]])
    transforms = np.stack([T[0], T[1], np.eye(4)])
    group_path, pose_path = write_deepmapping2(tmp_path / "dm2", 10, pairs, transforms,
                                               temporal_window=2, group_size=6)
    group = np.load(group_path)
    rel = np.load(pose_path)
    assert group.dtype == np.int64 and group.shape == (10, 6)
    assert rel.dtype == np.float32 and rel.shape == (10, 5, 6)
    assert (group[:, 0] == np.arange(10)).all()
    # frame 0: verified first in given order, then temporal 1, 2 (no -1 / -2), then repeat
    assert group[0].tolist() == [0, 9, 5, 1, 2, 9]
    np.testing.assert_allclose(rel[0, 0], se3_to_xyzrpy(T[0]), atol=1e-5)
    np.testing.assert_allclose(rel[0, 1], se3_to_xyzrpy(T[1]), atol=1e-5)
    assert (rel[0, 2:4] == 0).all()
    np.testing.assert_allclose(rel[0, 4], rel[0, 0])  # the repeat carries its pose
    # frame 9 is the dst side of (0, 9): inverted transform; its temporal neighbours are 8, 7
    assert group[9].tolist() == [9, 0, 3, 8, 7, 0]
    np.testing.assert_allclose(rel[9, 0], se3_to_xyzrpy(np.linalg.inv(T[0])), atol=1e-5)
    # frame 4: only temporal, nearest in time first
    assert group[4].tolist() == [4, 3, 5, 2, 6, 3]
    assert (rel[4] == 0).all()


def test_deepmapping2_degenerate_single_frame(tmp_path):
    group_path, pose_path = write_deepmapping2(tmp_path, 1, np.zeros((0, 2), int),
                                               np.zeros((0, 4, 4)), temporal_window=3)
    assert np.load(group_path).tolist() == [[0] * 8]
    assert np.load(pose_path).shape == (1, 7, 6)
