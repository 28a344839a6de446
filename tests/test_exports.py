"""Export round trips on real small runs (the CLI on the simulated fixtures): every file in RUN/export loads
in the tool it is meant for (pyarrow, networkx, igraph, GTSAM, DeepMapping2's arrays) and says the same thing
as edges.parquet; `export --format X` rewrites each format; broken or unfinished runs are one-line errors;
a dataset without poses runs through with evaluation skipped; `compare` reads the real metrics."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from pipeline import __version__
from stages import export
from stages.geometry.se3 import invert_se3, se3_to_xyzrpy
from stages.io.formats import EDGE_KINDS, edges_schema, frames_schema, read_table
from tests.conftest import SMALL_RUN_SETTINGS

ROOT = Path(__file__).resolve().parents[1]

# One torch thread: on 2 shared cores, 2 threads make train ~4x slower (oversubscription), same results.
ONE_THREAD = ["--set", "run.torch_threads=1"]
PANORAMA_ARGS = ["--epochs", "1", "--set", "ingest.panorama_height=32", "--set", "ingest.panorama_width=128",
                 "--set", "ingest.gray_width=128", "--set", "ingest.orb_features=200",
                 "--set", "verify.ransac_iterations=50", "--set", "verify.min_inliers=10",
                 "--set", "net.image_widths=[8,16]", "--set", "net.out_dim=32", "--set", "net.clusters=4",
                 "--set", "train.queries_per_batch=8", "--set", "train.negatives_per_query=4",
                 "--set", "evaluate.report_examples=0", "--quiet", *ONE_THREAD]


def cli(*args, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=timeout)


def shared_run(tmp_path_factory, dataset: Path, name: str, args: list[str]) -> Path:
    """Run the CLI into one folder per session: a second module asking for the same run reuses its cache."""
    run_dir = tmp_path_factory.getbasetemp() / "shared-runs" / name
    result = cli("run", dataset, "--out", run_dir, *args)
    assert result.returncode == 0, result.stderr
    return run_dir


@pytest.fixture(scope="module")
def lidar_run(small_lidar_run) -> Path:
    return small_lidar_run  # tests/conftest.py


@pytest.fixture(scope="module", params=["lidar", "panorama"])
def finished_run(request, tmp_path_factory):
    """(run dir, modality, frames) of a finished run of each modality."""
    if request.param == "lidar":
        return request.getfixturevalue("lidar_run"), "lidar", 120
    dataset = request.getfixturevalue("sim_panorama")
    return shared_run(tmp_path_factory, dataset, "panorama-small", PANORAMA_ARGS), "panorama", 80


def assert_same_table(actual: pa.Table, expected: pa.Table) -> None:
    """Equal schema and values, NaN equal to NaN (panorama edges have no ICP rmse: NaN, not null)."""
    assert actual.schema.remove_metadata().equals(expected.schema.remove_metadata())
    for name in expected.column_names:
        a, e = actual.column(name), expected.column(name)
        assert a.is_null().equals(e.is_null()), name
        if pa.types.is_floating(e.type):
            np.testing.assert_array_equal(a.to_numpy(zero_copy_only=False), e.to_numpy(zero_copy_only=False))
        else:
            assert a.to_pylist() == e.to_pylist(), name


def verified_rows(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(pairs (E, 2), relative poses (E, 4, 4)) of the verified edges in edges.parquet that g2o and DeepMapping2
    carry: those the consistency stage did not reject."""
    edges = pq.read_table(run_dir / "export" / "edges.parquet")
    verified = edges.filter(pc.equal(edges.column("kind"), "verified"))
    verified = verified.filter(pc.invert(pc.fill_null(pc.equal(verified.column("consistent"), False), False)))
    pairs = np.stack([verified.column("src").to_numpy(), verified.column("dst").to_numpy()], axis=1)
    poses = np.array(verified.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    return pairs.reshape(-1, 2), poses


def test_edges_parquet_schema_metadata_and_rows(finished_run):
    run_dir, modality, n = finished_run
    edges = read_table(run_dir / "export" / "edges.parquet", edges_schema())  # raises on a schema mismatch
    frames = read_table(run_dir / "export" / "frames.parquet", frames_schema())
    assert frames.num_rows == n and frames.column("frame").to_pylist() == list(range(n))

    info = json.loads((run_dir / "run.json").read_text())
    export_conf = {section: info["config"][section] for section in export.SECTIONS}
    expected_hash = hashlib.sha256(json.dumps(export_conf, sort_keys=True).encode()).hexdigest()
    for name in ("edges.parquet", "frames.parquet"):
        meta = {k.decode(): v.decode() for k, v in pq.read_schema(run_dir / "export" / name).metadata.items()}
        assert meta["tfvpr_pipeline_version"] == __version__
        assert meta["config_sha256"] == expected_hash, "the hash must identify the run's export config"
        assert meta["nodes"] == str(n) and meta["modality"] == modality

    src, dst = edges.column("src").to_numpy(), edges.column("dst").to_numpy()
    kinds = edges.column("kind").to_pylist()
    assert np.all(src < dst) and src.min() >= 0 and dst.max() < n
    assert set(kinds) <= set(EDGE_KINDS)
    assert max(Counter(zip(src.tolist(), dst.tolist(), kinds)).values()) == 1, "one row per (pair, kind)"
    window = info["config"]["temporal"]["window"]
    temporal = {(s, d) for s, d, k in zip(src.tolist(), dst.tolist(), kinds) if k == "temporal"}
    assert temporal == {(i, j) for i in range(n) for j in range(i + 1, min(i + window, n - 1) + 1)}

    pairs, poses = verified_rows(run_dir)
    assert len(pairs) > 0, "the small run verified no loop closure: the export checks below would be vacuous"
    assert all(abs(s - d) > window for s, d in pairs)
    rotations = poses[:, :3, :3]
    assert np.allclose(rotations @ np.swapaxes(rotations, 1, 2), np.eye(3), atol=1e-6)
    assert np.allclose(poses[:, 3], [0, 0, 0, 1])
    if modality == "panorama":  # two images give the direction of the translation, not its length
        assert np.allclose(np.linalg.norm(poses[:, :3, 3], axis=1), 1.0, atol=1e-6)
    other = edges.filter(pc.not_equal(edges.column("kind"), "verified"))
    assert other.column("relative_pose").null_count == other.num_rows


def test_graphml_loads_in_networkx_and_igraph_with_the_same_graph(finished_run):
    import igraph
    import networkx as nx

    run_dir, _, n = finished_run
    edges = pq.read_table(run_dir / "export" / "edges.parquet")
    expected = Counter(zip(edges.column("src").to_pylist(), edges.column("dst").to_pylist(),
                           edges.column("kind").to_pylist()))
    path = run_dir / "export" / "graph.graphml"

    graph = nx.read_graphml(path, node_type=int)
    assert graph.number_of_nodes() == n and graph.number_of_edges() == edges.num_rows
    got = Counter((min(a, b), max(a, b), data["kind"]) for a, b, data in graph.edges(data=True))
    assert got == expected

    ig = igraph.Graph.Read_GraphML(str(path))
    assert ig.vcount() == n and ig.ecount() == edges.num_rows
    ids = [int(v) for v in ig.vs["id"]]
    got = Counter((min(ids[e.source], ids[e.target]), max(ids[e.source], ids[e.target]), e["kind"]) for e in ig.es)
    assert got == expected


def test_g2o_loads_in_gtsam_and_equals_the_verified_edges(finished_run):
    import gtsam

    run_dir, _, n = finished_run
    graph, initial = gtsam.readG2o(str(run_dir / "export" / "loop_closures.g2o"), True)
    pairs, poses = verified_rows(run_dir)
    loaded = {}
    for i in range(graph.size()):
        factor = graph.at(i)
        assert isinstance(factor, gtsam.BetweenFactorPose3)
        loaded[tuple(factor.keys())] = factor.measured().matrix()
    assert set(loaded) == {(int(s), int(d)) for s, d in pairs}
    for (s, d), pose in zip(pairs, poses):
        assert np.allclose(loaded[(int(s), int(d))], pose, atol=1e-9)
    # the simulated datasets have poses: the ground-truth trajectory comes along as vertices
    trajectory = np.load(run_dir / "export" / "trajectory.npy")
    assert initial.size() == n
    assert np.allclose(initial.atPose3(n - 1).matrix(), trajectory[n - 1], atol=1e-9)


def test_deepmapping2_groups_start_with_self_and_carry_verified_poses(finished_run):
    run_dir, _, n = finished_run
    info = json.loads((run_dir / "run.json").read_text())
    g = info["config"]["export"]["group_size"]
    group = np.load(run_dir / "export" / "deepmapping2" / "group_matrix.npy")
    pairwise = np.load(run_dir / "export" / "deepmapping2" / "pairwise_pose.npy")
    assert group.shape == (n, g) and np.issubdtype(group.dtype, np.integer)
    assert pairwise.shape == (n, g - 1, 6) and pairwise.dtype == np.float32
    assert np.array_equal(group[:, 0], np.arange(n))
    assert group.min() >= 0 and group.max() < n

    pairs, poses = verified_rows(run_dir)
    degree = Counter(pairs.reshape(-1).tolist())
    for (s, d), pose in zip(pairs, poses):
        for row, other, transform in ((s, d, pose), (d, s, invert_se3(pose))):
            if degree[row] > g - 1:
                continue  # only the best G-1 verified neighbours fit in the row
            columns = np.flatnonzero(group[row, 1:] == other)
            assert columns.size, f"verified neighbour {other} missing from group row {row}"
            assert np.allclose(pairwise[row, columns[0]], se3_to_xyzrpy(transform), atol=1e-4)


def _copy_run(run_dir: Path, target: Path, with_export: bool = True) -> Path:
    """run.json (+ export/) of a finished run in a scratch folder, so the shared run stays intact."""
    target.mkdir()
    shutil.copy2(run_dir / "run.json", target / "run.json")
    if with_export:
        shutil.copytree(run_dir / "export", target / "export")
    return target


def test_export_command_rewrites_every_format(finished_run, tmp_path):
    run_dir, _, _ = finished_run
    copy = _copy_run(run_dir, tmp_path / "run")
    export_dir = copy / "export"
    originals = {p.relative_to(export_dir): p.read_bytes() for p in export_dir.rglob("*") if p.is_file()}
    written = {"graphml": ["graph.graphml"], "g2o": ["loop_closures.g2o"],
               "deepmapping2": ["deepmapping2/group_matrix.npy", "deepmapping2/pairwise_pose.npy"]}
    for fmt, names in written.items():
        for name in names:
            (export_dir / name).unlink()  # the command has to write them again, not leave them
        result = cli("export", copy, "--format", fmt)
        assert result.returncode == 0, result.stderr
        for name in names:
            assert (export_dir / name).read_bytes() == originals[Path(name)], name
            assert str(export_dir / name) in result.stdout

    edges_before = pq.read_table(export_dir / "edges.parquet")
    inode_before = (export_dir / "edges.parquet").stat().st_ino
    result = cli("export", copy, "--format", "parquet")
    assert result.returncode == 0, result.stderr
    assert (export_dir / "edges.parquet").stat().st_ino != inode_before, "parquet was not rewritten"
    assert_same_table(pq.read_table(export_dir / "edges.parquet"), edges_before)
    assert_same_table(pq.read_table(export_dir / "frames.parquet"), pq.read_table(run_dir / "export" / "frames.parquet"))
    assert (run_dir / "export" / "loop_closures.g2o").read_bytes() == originals[Path("loop_closures.g2o")]


def test_export_parquet_rewrite_keeps_the_file_metadata(lidar_run, tmp_path):
    copy = _copy_run(lidar_run, tmp_path / "run")
    before = pq.read_schema(copy / "export" / "edges.parquet").metadata
    result = cli("export", copy, "--format", "parquet")
    assert result.returncode == 0, result.stderr
    assert pq.read_schema(copy / "export" / "edges.parquet").metadata == before


def one_line_error(result, *needles):
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in result.stderr, result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_export_on_an_unfinished_run_names_the_missing_stage(lidar_run, tmp_path):
    unfinished = _copy_run(lidar_run, tmp_path / "unfinished", with_export=False)
    one_line_error(cli("export", unfinished, "--format", "g2o"), "export stage", "edges.parquet")


def test_export_refuses_an_edges_table_with_an_incompatible_schema(lidar_run, tmp_path):
    broken = _copy_run(lidar_run, tmp_path / "broken")
    edges = pq.read_table(broken / "export" / "edges.parquet")
    src = edges.schema.get_field_index("src")
    edges = edges.set_column(src, "src", pc.cast(edges.column("src"), pa.string())).drop_columns(["kind"])
    pq.write_table(edges, broken / "export" / "edges.parquet")
    before = (broken / "export" / "graph.graphml").read_bytes()
    one_line_error(cli("export", broken, "--format", "graphml"), "incompatible schema", "'src'", "'kind'",
                   "edges.parquet")
    assert (broken / "export" / "graph.graphml").read_bytes() == before, "a refused export must not touch files"


@pytest.fixture(scope="module")
def run_without_poses(sim_lidar, tmp_path_factory):
    """40 simulated scans without poses.txt, run as sptm (the cheapest variant: no verification)."""
    dataset = tmp_path_factory.mktemp("noposes") / "noposes"
    (dataset / "scans").mkdir(parents=True)
    for scan in sorted((sim_lidar / "scans").iterdir())[:40]:
        (dataset / "scans" / scan.name).symlink_to(scan)
    run_dir = tmp_path_factory.getbasetemp() / "shared-runs" / "noposes-sptm"
    # not --quiet: the skip is announced at info level
    result = cli("run", dataset, "--out", run_dir, "--variant", "sptm", "--epochs", "1", *SMALL_RUN_SETTINGS,
                 "--set", "net.point_widths=[16,32]", "--set", "net.out_dim=32", "--set", "net.clusters=4",
                 *ONE_THREAD)
    return run_dir, result


def test_a_dataset_without_poses_runs_skips_evaluation_and_still_reports(run_without_poses):
    run_dir, result = run_without_poses
    assert result.returncode == 0, result.stderr
    assert "evaluate skipped" in result.stderr and "no ground-truth poses" in result.stderr
    assert (run_dir / "report" / "report.html").is_file() and not (run_dir / "report" / "metrics.json").exists()
    assert "report:" in result.stdout
    frames = pq.read_table(run_dir / "export" / "frames.parquet")
    assert frames.num_rows == 40 and frames.column("gt_x").null_count == 40
    assert not (run_dir / "export" / "trajectory.npy").exists()
    assert "VERTEX" not in (run_dir / "export" / "loop_closures.g2o").read_text()


def test_compare_reads_the_metrics_of_real_runs(lidar_run, run_without_poses, tmp_path):
    lidar = lidar_run
    no_poses, _ = run_without_poses
    out = tmp_path / "cmp.md"
    result = cli("compare", lidar, no_poses, "--out", out)
    assert result.returncode == 0, result.stderr
    metrics = json.loads((lidar / "report" / "metrics.json").read_text())
    text = out.read_text()
    lidar_row = next(line for line in text.splitlines() if line.startswith(f"| {lidar.name} |"))
    cells = [c.strip() for c in lidar_row.strip("|").split("|")]
    assert cells[1:4] == ["lidar", "tfvpr", "2"]
    assert cells[4] == f"{100 * metrics['final']['recall@1']:.1f}"
    assert cells[10] == str(metrics["edges"]["verified"]["n_edges"])
    assert f"{no_poses.name}: no metrics: the dataset has no ground-truth poses" in text
    assert "no ground-truth poses" in result.stdout and lidar.name in result.stdout
    assert "## Ablation: lidar" in text and "| +A+F (TF-VPR) | 2 |" in text
