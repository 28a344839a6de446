"""Lay out a DeepMapping2 data folder from a finished LiDAR run.

    OUT/pcd/000000.pcd ...        one cloud per frame (x, y, z in the sensor frame), from the dataset
    OUT/pcd/gt_pose.npy           (N, 6) ground truth when the run has it, else zeros (DeepMapping2 wants the file)
    OUT/prior/group_matrix.npy    (N, G) int64: row i = [i, neighbours...] (RUN/export/deepmapping2)
    OUT/prior/pairwise_pose.npy   (N, G-1, 6) float32: each neighbour's pose in frame i
    OUT/prior/init_pose.npy       (N, 6) float32: the initial trajectory (--init-poses), else zeros

DeepMapping2 turns (x, y, z, roll, pitch, yaw) into a matrix with intrinsic XYZ Euler angles,
R = Rx(roll) Ry(pitch) Rz(yaw), while the pipeline's export uses ZYX; every 6-vector written here is
converted to DeepMapping2's convention.

    python examples/deepmapping2_folder.py runs/demo dm2/demo --init-poses odometry.txt
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository, for stages.*
from schemas.errors import PipelineError  # noqa: E402  (after the path setup)


def to_deepmapping2_vectors(transforms: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 6) x, y, z, roll, pitch, yaw with R = Rx(roll) Ry(pitch) Rz(yaw)."""
    from scipy.spatial.transform import Rotation

    shape = transforms.shape[:-2]
    flat = transforms.reshape(-1, 4, 4)
    angles = Rotation.from_matrix(flat[:, :3, :3]).as_euler("XYZ")  # upper case = intrinsic
    return np.concatenate([flat[:, :3, 3], angles], axis=1).reshape(shape + (6,))


def write_pcd(path: Path, xyz: np.ndarray) -> None:
    """Binary PCD v0.7 with float32 x y z (what open3d, and so DeepMapping2, reads)."""
    xyz = np.ascontiguousarray(xyz[:, :3], dtype="<f4")
    header = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
              f"WIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(xyz)}\nDATA binary\n")
    path.write_bytes(header.encode("ascii") + xyz.tobytes())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished LiDAR run directory")
    parser.add_argument("out", type=Path, help="DeepMapping2 trajectory folder to create (e.g. data/MINE/0001)")
    parser.add_argument("--dataset", type=Path, default=None, help="the run's dataset (default: from RUN/run.json)")
    parser.add_argument("--init-poses", type=Path, default=None,
                        help="KITTI-style poses (e.g. your odometry) for prior/init_pose.npy; default zeros")
    args = parser.parse_args()

    import pyarrow.parquet as pq

    from stages.geometry.se3 import xyzrpy_to_se3
    from stages.io.dataset import load_frame, open_dataset
    from stages.io.textfiles import read_pose_file

    export = args.run / "export"
    for name in ("frames.parquet", "deepmapping2/group_matrix.npy", "deepmapping2/pairwise_pose.npy"):
        if not (export / name).is_file():
            raise SystemExit(f"error: {export / name} not found (run `tfvpr-pipeline run` first)")
    if args.out.exists() and any(args.out.iterdir()):
        raise SystemExit(f"error: {args.out} exists and is not empty")
    info = json.loads((args.run / "run.json").read_text())
    dataset = args.dataset or Path(info["dataset"])
    ingest = info.get("config", {}).get("ingest", {})  # a ROS bag: the topics the run read
    spec = open_dataset(dataset, ingest.get("topic", ""), ingest.get("odom_topic", ""))
    if spec.modality != "lidar":
        raise SystemExit(f"error: DeepMapping2 maps LiDAR scans; {dataset} is {spec.modality}")

    sources = pq.read_table(export / "frames.parquet", columns=["source"]).column("source").to_pylist()
    index_of = {record.source: k for k, record in enumerate(spec.frames)}  # frames dropped by ingest are skipped
    missing = [s for s in sources if s not in index_of]
    if missing:
        raise SystemExit(f"error: {dataset} has no frame {missing[0]!r}: is it the run's dataset?")
    n = len(sources)

    pcd_dir, prior_dir = args.out / "pcd", args.out / "prior"
    pcd_dir.mkdir(parents=True, exist_ok=True)
    prior_dir.mkdir(exist_ok=True)
    for frame, source in enumerate(sources):
        write_pcd(pcd_dir / f"{frame:06d}.pcd", load_frame(spec, index_of[source]))

    group = np.load(export / "deepmapping2" / "group_matrix.npy")
    pairwise_zyx = np.load(export / "deepmapping2" / "pairwise_pose.npy").astype(np.float64)
    pairwise = to_deepmapping2_vectors(xyzrpy_to_se3(pairwise_zyx)).astype(np.float32)
    np.save(prior_dir / "group_matrix.npy", group)
    np.save(prior_dir / "pairwise_pose.npy", pairwise)

    if args.init_poses is not None:
        init = read_pose_file(args.init_poses)
        if len(init) != n:
            raise SystemExit(f"error: {args.init_poses} has {len(init)} poses for {n} frames")
        init_pose = to_deepmapping2_vectors(init)
    else:
        print("note: no --init-poses: prior/init_pose.npy is all zeros (give an odometry for a useful start)")
        init_pose = np.zeros((n, 6))
    np.save(prior_dir / "init_pose.npy", init_pose.astype(np.float32))

    trajectory = export / "trajectory.npy"
    gt = to_deepmapping2_vectors(np.load(trajectory)) if trajectory.is_file() else np.zeros((n, 6))
    np.save(pcd_dir / "gt_pose.npy", gt.astype(np.float32))
    print(f"wrote {n} clouds, group matrix {group.shape}, pairwise poses {pairwise.shape} into {args.out}"
          + ("" if trajectory.is_file() else " (no ground truth: pcd/gt_pose.npy is zeros)"))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except PipelineError as exc:  # bad input (a poses file, a dataset): one line, as the CLI gives it
        sys.exit(f"error: {exc}")
