"""Export: the topology graph and SLAM-ready files, written under export/ and model/ of the entry
(published as RUN/export and RUN/model)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stages.learning.labels import csr_pairs, load_labels
from stages.retrieval.neighbours import feature_candidates, pair_distances

VERSION = 2  # 2: edges.consistent; rejected closures left out of g2o / DeepMapping2; trajectory files
SECTIONS = ("export", "expand", "temporal", "ingest", "consistency")
FORMATS = ("parquet", "graphml", "g2o", "deepmapping2")


def build_edges(n: int, descriptors: np.ndarray, sets: dict, decisions: pa.Table, expand: dict,
                closures: pa.Table | None = None) -> pa.Table:
    """One row per undirected pair: temporal, verified, and retrieved (final-model neighbour under tau_i,
    never verified). `closures` (the consistency stage's verdicts) fills `consistent` of verified rows."""
    from stages.io.formats import edges_schema

    schema = edges_schema()
    rows, cols = csr_pairs(sets["temporal"])
    upper = rows < cols
    t_src, t_dst = rows[upper], cols[upper]

    def dist(a, b):
        return pair_distances(descriptors, a, b)

    accepted = decisions.filter(decisions.column("accepted"))
    space = expand.get("space", "learned")  # retrieved edges: the final descriptor's neighbours under tau_i
    v_src = accepted.column("src").to_numpy()
    v_dst = accepted.column("dst").to_numpy()
    decided = (decisions.column("src").to_numpy() * n + decisions.column("dst").to_numpy()).astype(np.int64)
    found = feature_candidates(descriptors, sets["temporal"], sets["nonneg"], top_k=expand["top_k"],
                               tau_rule=expand["tau_rule"], max_per_frame=expand["max_candidates_per_frame"],
                               exclude_codes=decided, exact_max_frames=expand["exact_max_frames"],
                               chunk=expand["chunk_frames"])
    parts = []
    for kind, src, dst, extra in (
            ("temporal", t_src, t_dst, {}),
            ("verified", v_src, v_dst, {
                "score": accepted.column("score"), "rmse": accepted.column("rmse"),
                "inliers": pa.array(np.where(accepted.column("inliers").to_numpy() < 0, None,
                                             accepted.column("inliers").to_numpy()).tolist(), pa.int32()),
                "epoch": accepted.column("epoch"), "relative_pose": accepted.column("relative_pose"),
                "consistent": _verdicts(n, v_src, v_dst, closures),
                "proposed_by": accepted.column("proposed_by")}),
            ("retrieved", found["src"], found["dst"], {
                "proposed_by": pa.array([space] * len(found["src"]), pa.string())})):
        m = len(src)
        columns = {"src": pa.array(src, pa.int64()), "dst": pa.array(dst, pa.int64()),
                   "kind": pa.array([kind] * m, pa.string()),
                   "feature_distance": pa.array(dist(src, dst) if m else np.zeros(0, np.float32), pa.float32())}
        for field in schema:
            if field.name not in columns:
                columns[field.name] = extra.get(field.name, pa.nulls(m, field.type))
        parts.append(pa.table({f.name: columns[f.name] for f in schema}).cast(schema))
    table = pa.concat_tables(parts)
    return table.sort_by([("src", "ascending"), ("dst", "ascending")])


def _verdicts(n: int, src: np.ndarray, dst: np.ndarray, closures: pa.Table | None) -> pa.Array:
    """consistent per verified pair (null without a consistency stage, or for a pair it did not judge)."""
    if closures is None:
        return pa.nulls(len(src), pa.bool_())
    codes = closures.column("src").to_numpy() * n + closures.column("dst").to_numpy()
    verdict = dict(zip(codes.tolist(), closures.column("consistent").to_pylist()))
    return pa.array([verdict.get(int(a) * n + int(b)) for a, b in zip(src, dst)], pa.bool_())


def table_metadata(conf: dict, n: int, modality: str, version: str) -> dict[str, str]:
    digest = json.dumps(conf, sort_keys=True)
    import hashlib

    return {"tfvpr_pipeline_version": version, "config_sha256": hashlib.sha256(digest.encode()).hexdigest(),
            "nodes": str(n), "modality": modality}


def write_formats(export_dir: Path, formats: tuple[str, ...], frames: pa.Table, edges: pa.Table,
                  poses: np.ndarray | None, meta: dict, conf: dict, version: str) -> None:
    from stages.io.formats import write_deepmapping2, write_g2o, write_graphml, write_table

    n = frames.num_rows
    verified = edges.filter(pa.compute.equal(edges.column("kind"), "verified"))
    if not conf.get("consistency", {}).get("keep_rejected", False):  # closures judged inconsistent stay out
        verified = verified.filter(pa.compute.invert(pa.compute.fill_null(
            pa.compute.equal(verified.column("consistent"), False), False)))
    pairs = np.stack([verified.column("src").to_numpy(), verified.column("dst").to_numpy()], axis=1).reshape(-1, 2)
    transforms = np.array(verified.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    if "parquet" in formats:
        metadata = table_metadata(conf, n, meta["modality"], version)
        write_table(export_dir / "edges.parquet", edges, metadata)
        write_table(export_dir / "frames.parquet", frames, metadata)
    if "graphml" in formats:
        write_graphml(export_dir / "graph.graphml", frames, edges)
    if "g2o" in formats:
        score = np.nan_to_num(verified.column("score").to_numpy(zero_copy_only=False).astype(np.float64))
        if meta["modality"] != "lidar":  # inlier counts -> a 0..1 confidence
            score = np.minimum(score / 100.0, 1.0)
        write_g2o(export_dir / "loop_closures.g2o", pairs, transforms,
                  conf["export"]["information_scale"] * np.maximum(score, 1e-3), poses)
    if "deepmapping2" in formats:
        dm2 = export_dir / "deepmapping2"
        dm2.mkdir(exist_ok=True)
        order = np.argsort(-np.nan_to_num(verified.column("score").to_numpy(zero_copy_only=False)), kind="stable")
        write_deepmapping2(dm2, n, pairs[order], transforms[order], conf["temporal"]["window"],
                           conf["export"]["group_size"])


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    from stages.describe import SPACE_FILE, load_descriptors

    frames_dir = inputs["frames"]
    meta = json.loads((frames_dir / "meta.json").read_text())
    frames = pq.read_table(frames_dir / "frames.parquet")
    descriptors = load_descriptors(inputs["model"])
    sets, decisions = load_labels(inputs["labels"])
    closures = None
    if "consistency" in inputs:
        closures = pq.read_table(inputs["consistency"] / "closures.parquet")
    learned = (inputs["model"] / "checkpoint.pt").is_file()  # else a training-free baseline's describe entry
    space = "learned" if learned else "training_free"
    edges = build_edges(frames.num_rows, descriptors, sets, decisions, {**conf["expand"], "space": space}, closures)
    poses = np.load(frames_dir / "poses.npy") if (frames_dir / "poses.npy").is_file() else None
    export_dir = out / "export"
    export_dir.mkdir()
    write_formats(export_dir, FORMATS, frames, edges, poses, meta, conf, env.version)
    np.save(export_dir / "descriptors.npy", np.asarray(getattr(descriptors, "vectors", descriptors), np.float32))
    if "consistency" in inputs:
        write_trajectories(export_dir, inputs["consistency"], frames)
    if poses is not None:  # the initial trajectory behind the g2o vertices, for `export --format g2o`
        np.save(export_dir / "trajectory.npy", poses)
    # the trained network plus what is needed to preprocess a new sequence the same way
    model_dir = out / "model"
    extra = {"modality": meta["modality"], "ingest": conf["ingest"]}
    if not learned:  # a training-free baseline: its learned parts, if any
        model_dir.mkdir()
        for name in (SPACE_FILE, "vocabulary.npy", "pca.npz"):
            if (inputs["model"] / name).is_file():
                shutil.copyfile(inputs["model"] / name, model_dir / name)
        (model_dir / "baseline.json").write_text(json.dumps(extra, indent=2))
    else:
        from stages.learning.nets import save_model

        model, _ = _rebuild(inputs["model"])
        save_model(model_dir, model, extra)
    kinds = edges.column("kind").to_numpy(zero_copy_only=False)
    return {"edges": edges.num_rows, **{k: int((kinds == k).sum()) for k in ("temporal", "verified", "retrieved")}}


def write_trajectories(export_dir: Path, consistency_dir: Path, frames: pa.Table) -> None:
    """poses_odometry / poses_optimized as KITTI (.txt) and TUM (.tum) files, in the first frame's coordinates."""
    from stages.io.trajectory import frame_times, write_kitti, write_tum

    times = frame_times(frames.column("timestamp").to_pylist(), frames.num_rows)
    for name in ("odometry", "optimized"):
        poses = np.load(consistency_dir / f"{name}.npy")
        write_kitti(export_dir / f"poses_{name}.txt", poses)
        write_tum(export_dir / f"poses_{name}.tum", poses, times)


def _rebuild(train_dir: Path):
    """Model weights from a train checkpoint (the optimizer state is not shipped)."""
    from stages.learning.nets import network_from_spec
    from stages.learning.training import load_checkpoint, make_optimizer

    spec = json.loads((train_dir / "network.json").read_text())
    model = network_from_spec(spec)
    load_checkpoint(train_dir / "checkpoint.pt", model, make_optimizer(model))
    return model, spec


def rewrite(run_dir: Path, fmt: str, version: str) -> list[Path]:
    """`tfvpr-pipeline export RUN --format F`: rewrite one format in RUN/export from the published files
    (`version`, the running tool's, is stamped into rewritten Parquet metadata)."""
    from schemas.errors import PipelineError
    from stages.io.formats import edges_schema, frames_schema, read_table

    export_dir = run_dir / "export"
    if not (export_dir / "edges.parquet").is_file():
        raise PipelineError("the export stage has not finished in this run (no export/edges.parquet); "
                            "run `tfvpr-pipeline run` first", where=run_dir)
    edges = read_table(export_dir / "edges.parquet", edges_schema())
    frames = read_table(export_dir / "frames.parquet", frames_schema())
    run_info = json.loads((run_dir / "run.json").read_text())
    # what the export stage hashed (a run from before the consistency stage has no such section)
    conf = {section: run_info["config"].get(section, {}) for section in SECTIONS}
    meta = {"modality": run_info["modality"]}
    trajectory = export_dir / "trajectory.npy"
    poses = np.load(trajectory) if trajectory.is_file() else None
    # write into a staging copy so a failure leaves the published export untouched
    staging = run_dir / ".export.rewrite"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    write_formats(staging, (fmt,), frames, edges, poses, meta, conf, version)
    written = []
    for path in staging.rglob("*"):
        if path.is_file():
            dest = export_dir / path.relative_to(staging)
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.exists():
                dest.unlink()  # break the hard link to the cache entry before replacing
            shutil.move(str(path), dest)
            written.append(dest)
    shutil.rmtree(staging)
    return written

