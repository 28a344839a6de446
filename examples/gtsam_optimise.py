"""Correct a drifting odometry with the run's loop closures in GTSAM (pose-graph optimisation).

Loop closures come from RUN/export/loop_closures.g2o (read with gtsam.readG2o); the odometry is a
KITTI-style poses file (12 numbers a line: the 3x4 sensor-to-world matrix of each frame, one line per
frame of the run). Odometry steps become BetweenFactors; loop closures get a robust noise model (Huber or
Cauchy) so that a wrong one cannot bend the whole trajectory. Writes the corrected trajectory in the same
KITTI format and, when a reference trajectory is known, prints the ATE before and after.

    python examples/gtsam_optimise.py runs/demo --odometry odom.txt --out corrected.txt
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository, for stages.evaluation.metrics
from schemas.errors import PipelineError  # noqa: E402  (after the path setup)


def write_kitti_poses(path: Path, poses: np.ndarray) -> None:
    np.savetxt(path, poses[:, :3, :].reshape(len(poses), 12), fmt="%.9e")


def robust_model(kind: str, k: float, base):
    import gtsam

    estimator = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}[kind]
    return gtsam.noiseModel.Robust.Create(estimator.Create(k), base)


def optimise(odometry: np.ndarray, g2o_path: Path, sigma_m: float, sigma_rad: float, robust: str,
             robust_k: float) -> tuple[np.ndarray, int]:
    """(corrected poses (N, 4, 4), number of loop closures used)."""
    import gtsam

    loops, _ = gtsam.readG2o(str(g2o_path), True)  # its vertices (if any) are ground truth: not used
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    n = len(odometry)
    for k, pose in enumerate(odometry):
        initial.insert(k, gtsam.Pose3(pose))
    # Pose3 tangent order is (rotation, translation)
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(odometry[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    step_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rad] * 3 + [sigma_m] * 3))
    for k in range(n - 1):
        step = np.linalg.inv(odometry[k]) @ odometry[k + 1]  # frame k+1 in frame k, like a g2o edge
        graph.add(gtsam.BetweenFactorPose3(k, k + 1, gtsam.Pose3(step), step_noise))
    used = 0
    for index in range(loops.size()):
        factor = loops.at(index)
        i, j = factor.keys()
        if max(i, j) >= n:
            raise SystemExit(f"error: loop closure {i}-{j} refers to a frame beyond the odometry ({n} poses)")
        graph.add(gtsam.BetweenFactorPose3(i, j, factor.measured(),
                                           robust_model(robust, robust_k, factor.noiseModel())))
        used += 1
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    return np.stack([result.atPose3(k).matrix() for k in range(n)]), used


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished run directory")
    parser.add_argument("--odometry", type=Path, required=True, help="KITTI-style poses file, one line per frame")
    parser.add_argument("--out", type=Path, required=True, help="corrected trajectory to write (KITTI format)")
    parser.add_argument("--reference", type=Path, default=None,
                        help="KITTI poses to score against (default: RUN/export/trajectory.npy when present)")
    parser.add_argument("--odometry-sigma-m", type=float, default=0.05, help="odometry step noise, metres")
    parser.add_argument("--odometry-sigma-rad", type=float, default=0.01, help="odometry step noise, radians")
    parser.add_argument("--robust", choices=("huber", "cauchy"), default="huber", help="loop-closure kernel")
    parser.add_argument("--robust-k", type=float, default=1.345, help="kernel width (whitened units)")
    parser.add_argument("--json", type=Path, default=None, help="also write the ATE figures as JSON")
    args = parser.parse_args()

    from stages.evaluation.metrics import absolute_trajectory_error
    from stages.io.textfiles import read_pose_file

    g2o_path = args.run / "export" / "loop_closures.g2o"
    if not g2o_path.is_file():
        raise SystemExit(f"error: {g2o_path} not found (run `tfvpr-pipeline run` first)")
    odometry = read_pose_file(args.odometry)
    corrected, used = optimise(odometry, g2o_path, args.odometry_sigma_m, args.odometry_sigma_rad,
                               args.robust, args.robust_k)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_kitti_poses(args.out, corrected)
    print(f"optimised {len(odometry)} poses with {used} loop closures ({args.robust}); wrote {args.out}")

    reference = None
    if args.reference is not None:
        reference = read_pose_file(args.reference)
    elif (args.run / "export" / "trajectory.npy").is_file():
        reference = np.load(args.run / "export" / "trajectory.npy")
    summary = {"poses": len(odometry), "loop_closures": used}
    if reference is not None:
        if reference.shape != odometry.shape:
            raise SystemExit(f"error: reference has {len(reference)} poses, odometry {len(odometry)}")
        summary["ate_before_m"] = absolute_trajectory_error(odometry, reference)
        summary["ate_after_m"] = absolute_trajectory_error(corrected, reference)
        print(f"ATE before: {summary['ate_before_m']:.3f} m   after: {summary['ate_after_m']:.3f} m")
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except PipelineError as exc:  # bad input (a poses file, a dataset): one line, as the CLI gives it
        sys.exit(f"error: {exc}")
