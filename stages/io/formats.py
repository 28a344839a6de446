"""Export formats: Parquet tables, GraphML, g2o and DeepMapping2 inputs (SE(3) helpers: stages.geometry.se3).

Pose conventions (shared by the whole pipeline):
- A pose is a 4x4 float64 sensor-to-world matrix, z up.
- The relative pose of a pair (src, dst) is the 4x4 T mapping points of dst into src's frame:
  p_src = T @ p_dst (= inv(P_src) @ P_dst with known poses). This is also g2o's EDGE_SE3
  measurement for `EDGE i j` with i = src, j = dst.
- Euler angles are ZYX: R = Rz(yaw) @ Ry(pitch) @ Rx(roll); a 6-vector is (x, y, z, roll, pitch, yaw).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from schemas.errors import PipelineError
from stages.geometry.se3 import invert_se3, rotation_to_quaternion, se3_to_xyzrpy
from stages.io.atomic import atomic_write

EDGE_KINDS = ("temporal", "verified", "retrieved")


# --------------------------------------------------------------------------- Parquet
def edges_schema() -> pa.Schema:
    """edges.parquet: one row per undirected edge, src < dst."""
    return pa.schema([
        pa.field("src", pa.int64(), nullable=False),
        pa.field("dst", pa.int64(), nullable=False),
        pa.field("kind", pa.string(), nullable=False),  # temporal | verified | retrieved
        pa.field("feature_distance", pa.float32()),  # descriptor L2 distance
        pa.field("score", pa.float32()),  # ICP fitness or RANSAC inlier count
        pa.field("rmse", pa.float32()),
        pa.field("inliers", pa.int32()),
        pa.field("epoch", pa.int32()),  # epoch the edge was found
        # row-major 4x4 mapping dst points into src's frame
        pa.field("relative_pose", pa.list_(pa.float64(), 16)),
        # verified: agrees with the odometry and the other closures (consistency stage); else null
        pa.field("consistent", pa.bool_()),
        # verified / retrieved: the descriptor space that proposed the pair: learned | training_free | both
        pa.field("proposed_by", pa.string()),
    ])


def frames_schema() -> pa.Schema:
    """frames.parquet: one row per frame, in time order."""
    return pa.schema([
        pa.field("frame", pa.int64(), nullable=False),
        pa.field("source", pa.string(), nullable=False),  # file or log line of the frame
        pa.field("run", pa.int32(), nullable=False),
        pa.field("timestamp", pa.float64()),
        pa.field("gt_x", pa.float64()),
        pa.field("gt_y", pa.float64()),
        pa.field("gt_z", pa.float64()),
        pa.field("gt_yaw", pa.float64()),
    ])


def write_table(path, table: pa.Table, metadata: dict[str, str]) -> None:
    """Write `table` to Parquet at `path` atomically, with `metadata` as file-level key-values."""
    import pyarrow.parquet as pq

    merged = dict(table.schema.metadata or {})
    merged.update({str(k).encode(): str(v).encode() for k, v in (metadata or {}).items()})
    table = table.replace_schema_metadata(merged)
    atomic_write(Path(path), lambda tmp: pq.write_table(table, tmp))


def read_table_metadata(path) -> dict[str, str]:
    """The file-level key-value metadata written by write_table (Arrow's own keys left out)."""
    import pyarrow.parquet as pq

    try:
        raw = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowException) as exc:
        raise PipelineError(f"not a readable Parquet file ({exc})", where=path) from exc
    return {k.decode(): v.decode() for k, v in raw.items() if not k.startswith(b"ARROW:")}


def read_table(path, expected_schema: pa.Schema) -> pa.Table:
    """Read a Parquet table and check it against `expected_schema`.

    Every expected column must exist with the same type, and non-nullable columns must hold no
    nulls; extra columns are dropped. Returns the columns in schema order, file metadata kept.
    Raises PipelineError naming the file otherwise (missing, unreadable, incompatible).
    """
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise PipelineError("file not found", where=path)
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise PipelineError(f"not a readable Parquet file ({exc})", where=path) from exc
    problems = []
    for field in expected_schema:
        if field.name not in table.schema.names:
            problems.append(f"missing column {field.name!r}")
            continue
        actual = table.schema.field(field.name)
        if not actual.type.equals(field.type):
            problems.append(f"column {field.name!r} is {actual.type}, expected {field.type}")
        elif not field.nullable and table.column(field.name).null_count:
            problems.append(f"column {field.name!r} has nulls")
    if problems:
        raise PipelineError("incompatible schema: " + "; ".join(problems), where=path)
    metadata = table.schema.metadata
    table = table.select(expected_schema.names)
    return table.cast(expected_schema.with_metadata(metadata))


# --------------------------------------------------------------------------- GraphML
def _column(table: pa.Table, name: str):
    """A column as a numpy array (float nan / object None for nulls), or None if absent."""
    if name not in table.schema.names:
        return None
    return table.column(name).to_numpy(zero_copy_only=False)


def _pose_matrix_column(table: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """relative_pose as (E, 4, 4) float64 and an (E,) mask of rows that have one."""
    n = table.num_rows
    if "relative_pose" not in table.schema.names or n == 0:
        return np.zeros((n, 4, 4)), np.zeros(n, dtype=bool)
    arr = table.column("relative_pose").combine_chunks()
    valid = arr.is_valid().to_numpy(zero_copy_only=False)
    flat = arr.values.to_numpy(zero_copy_only=False).astype(np.float64)
    flat = flat[arr.offset * 16:(arr.offset + n) * 16]
    return flat.reshape(n, 4, 4), valid


def write_graphml(path, frames: pa.Table, edges: pa.Table) -> None:
    """Write the topology graph as GraphML (networkx writer; networkx and igraph read it).

    Nodes: id = frame index, attributes source, run and, when known, timestamp, gt_x, gt_y, gt_z,
    gt_yaw (GraphML has no null: unknown values are left out). Edges: kind and, when known,
    feature_distance, score, rmse, inliers, epoch, consistent, proposed_by and the relative pose as x, y, z, roll, pitch, yaw
    (ZYX, dst in src's frame). Parallel edges (same pair, several kinds) are kept.
    """
    import networkx as nx

    graph = nx.MultiGraph()
    frame_ids = _column(frames, "frame")
    node_cols = {
        "source": (_column(frames, "source"), str),
        "run": (_column(frames, "run"), int),
        "timestamp": (_column(frames, "timestamp"), float),
        "gt_x": (_column(frames, "gt_x"), float),
        "gt_y": (_column(frames, "gt_y"), float),
        "gt_z": (_column(frames, "gt_z"), float),
        "gt_yaw": (_column(frames, "gt_yaw"), float),
    }
    for row in range(frames.num_rows):
        graph.add_node(int(frame_ids[row]), **_present(node_cols, row))

    pose, has_pose = _pose_matrix_column(edges)
    xyzrpy = se3_to_xyzrpy(pose) if edges.num_rows else np.zeros((0, 6))
    edge_cols = {
        "kind": (_column(edges, "kind"), str),
        "feature_distance": (_column(edges, "feature_distance"), float),
        "score": (_column(edges, "score"), float),
        "rmse": (_column(edges, "rmse"), float),
        "inliers": (_column(edges, "inliers"), int),
        "epoch": (_column(edges, "epoch"), int),
        "consistent": (_column(edges, "consistent"), bool),
        "proposed_by": (_column(edges, "proposed_by"), str),
    }
    for axis, name in enumerate(("x", "y", "z", "roll", "pitch", "yaw")):
        edge_cols[name] = (np.where(has_pose, xyzrpy[:, axis], np.nan), float)
    src, dst = _column(edges, "src"), _column(edges, "dst")
    for row in range(edges.num_rows):
        graph.add_edge(int(src[row]), int(dst[row]), **_present(edge_cols, row))

    def write(tmp: Path) -> None:
        nx.write_graphml(graph, tmp, named_key_ids=True)

    atomic_write(Path(path), write)


def _present(columns: dict, row: int) -> dict:
    """Attributes of one row with consistent Python types, nulls and NaNs left out."""
    attrs = {}
    for name, (values, kind) in columns.items():
        if values is None:
            continue
        value = values[row]
        if value is None or (isinstance(value, float | np.floating) and np.isnan(value)):
            continue
        attrs[name] = kind(value)
    return attrs


# --------------------------------------------------------------------------- g2o
def write_g2o(path, edges, transforms, information_weights, vertex_poses=None, *,
              information=None) -> None:
    """Write a pose graph in g2o's 3D text format (gtsam.readG2o(path, True) loads it).

    edges (E, 2) int: (i, j); transforms (E, 4, 4): T mapping j's points into i's frame, i.e. the
    measurement inv(X_i) @ X_j; information_weights (E,) scale each edge's information matrix;
    vertex_poses (N, 4, 4) or None: VERTEX_SE3:QUAT lines for ids 0..N-1 when given.
    information: base 6x6 information matrix in g2o order (x, y, z, then rotation), identity
    when None. Each edge gets the 21 upper-triangular entries of weight * information, row by row.
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    transforms = np.asarray(transforms, dtype=np.float64).reshape(-1, 4, 4)
    weights = np.asarray(information_weights, dtype=np.float64).reshape(-1)
    if not (edges.shape[0] == transforms.shape[0] == weights.shape[0]):
        raise ValueError(f"{edges.shape[0]} edges, {transforms.shape[0]} transforms, "
                         f"{weights.shape[0]} weights")
    base = np.eye(6) if information is None else np.asarray(information, dtype=np.float64)
    if base.shape != (6, 6):
        raise ValueError(f"information must be 6x6, got {base.shape}")
    upper = np.triu_indices(6)

    lines = []
    if vertex_poses is not None:
        poses = np.asarray(vertex_poses, dtype=np.float64).reshape(-1, 4, 4)
        quats = rotation_to_quaternion(poses[:, :3, :3])
        for vid, (pose, quat) in enumerate(zip(poses, quats)):
            lines.append(f"VERTEX_SE3:QUAT {vid} " + _numbers(np.concatenate([pose[:3, 3], quat])))
    quats = rotation_to_quaternion(transforms[:, :3, :3]) if len(transforms) else np.zeros((0, 4))
    for (i, j), T, quat, w in zip(edges, transforms, quats, weights):
        info = (w * base)[upper]
        lines.append(f"EDGE_SE3:QUAT {int(i)} {int(j)} "
                     + _numbers(np.concatenate([T[:3, 3], quat, info])))

    def write(tmp: Path) -> None:
        tmp.write_text("\n".join(lines) + ("\n" if lines else ""))

    atomic_write(Path(path), write)


def _numbers(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


# --------------------------------------------------------------------------- DeepMapping2
def write_deepmapping2(directory, n_frames: int, verified_pairs, verified_transforms,
                       temporal_window: int, group_size: int = 8) -> tuple[Path, Path]:
    """Write DeepMapping2's neighbourhood inputs into `directory`.

    group_matrix.npy (N, G) int64: row i = [i, neighbours...]. Neighbours are, in this order:
      1. verified neighbours of i, in the order of `verified_pairs` (best first), each once;
      2. temporal neighbours i-1, i+1, i-2, i+2, ... up to `temporal_window`, clipped to
         0..N-1, skipping any already listed;
      3. if still short of G-1, the list so far repeated cyclically (i itself if it is empty).
    pairwise_pose.npy (N, G-1, 6) float32: for column c+1 of row i, the pose of that neighbour
      relative to frame i as (x, y, z, roll, pitch, yaw), ZYX: the transform mapping the
      neighbour's points into frame i. A verified pair (src, dst) with transform T (dst -> src)
      gives T for row src and inv(T) for row dst. Temporal neighbours (no known pose) get zeros.
    Returns the two paths.
    """
    n = int(n_frames)
    g = int(group_size)
    if g < 1:
        raise ValueError("group_size must be >= 1")
    pairs = np.asarray(verified_pairs, dtype=np.int64).reshape(-1, 2)
    transforms = np.asarray(verified_transforms, dtype=np.float64).reshape(-1, 4, 4)
    if pairs.shape[0] != transforms.shape[0]:
        raise ValueError(f"{pairs.shape[0]} verified pairs but {transforms.shape[0]} transforms")
    if pairs.size and (pairs.min() < 0 or pairs.max() >= n):
        raise ValueError(f"verified pairs refer to frames outside 0..{n - 1}")

    # both directions of every verified pair, in the given order
    pose_forward = se3_to_xyzrpy(transforms) if len(transforms) else np.zeros((0, 6))
    pose_backward = se3_to_xyzrpy(invert_se3(transforms)) if len(transforms) else np.zeros((0, 6))
    verified: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(n)]
    for (a, b), fwd, bwd in zip(pairs, pose_forward, pose_backward):
        if a == b:
            continue
        verified[a].append((int(b), fwd))
        verified[b].append((int(a), bwd))

    zeros = np.zeros(6)
    group = np.empty((n, g), dtype=np.int64)
    relative = np.zeros((n, max(g - 1, 0), 6), dtype=np.float32)
    offsets = [s * d for d in range(1, max(int(temporal_window), 0) + 1) for s in (-1, 1)]
    for i in range(n):
        chosen: list[tuple[int, np.ndarray]] = []
        seen = {i}
        for j, pose in verified[i]:
            if j not in seen and len(chosen) < g - 1:
                chosen.append((j, pose))
                seen.add(j)
        for off in offsets:
            if len(chosen) >= g - 1:
                break
            j = i + off
            if 0 <= j < n and j not in seen:
                chosen.append((j, zeros))
                seen.add(j)
        if not chosen:
            chosen = [(i, zeros)]
        filled = [chosen[c % len(chosen)] for c in range(g - 1)]
        group[i, 0] = i
        for c, (j, pose) in enumerate(filled):
            group[i, c + 1] = j
            relative[i, c] = pose

    directory = Path(directory)
    group_path = directory / "group_matrix.npy"
    pose_path = directory / "pairwise_pose.npy"
    atomic_write(group_path, lambda tmp: _save_npy(tmp, group))
    atomic_write(pose_path, lambda tmp: _save_npy(tmp, relative))
    return group_path, pose_path


def _save_npy(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as fh:  # a file handle: np.save would append ".npy" to the temp name
        np.save(fh, array)
