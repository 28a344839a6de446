"""Downstream check: do the exported loop closures fix a drifting trajectory in GTSAM?

RUN/export/loop_closures.g2o is loaded with gtsam.readG2o (its EDGE_SE3:QUAT lines become
BetweenFactorPose3), each closure wrapped in a robust noise model; a simulated, seeded odometry
(the ground-truth relative motions of consecutive frames, each perturbed by Gaussian noise plus a
constant yaw bias, so the error accumulates like wheel / LiDAR odometry does) supplies the chain.
The optimised trajectory is compared with the drifting one by absolute trajectory error (Umeyama-
aligned position RMSE, stages.evaluation.metrics.absolute_trajectory_error) against the run's ground truth
(RUN/export/trajectory.npy, present when the dataset has poses). LiDAR runs only: panorama closures
carry a translation direction, not a metric translation.

    cd /work/main && /tmp/v1/bin/python bench/downstream_gtsam.py [--frames 500] [--epochs 3] [--run RUN]

Without --run it simulates a LiDAR dataset (--frames, --seed) and runs the pipeline on it with the
default settings (a rerun reuses the cache in --workdir). Writes bench/results/downstream.json.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from schemas.errors import PipelineError  # noqa: E402
from stages.geometry.se3 import invert_se3, xyzrpy_to_se3  # noqa: E402
from stages.evaluation.metrics import absolute_trajectory_error  # noqa: E402


@dataclass
class OdometryNoise:
    """Per-step noise of the simulated odometry (standard deviations) and its systematic yaw bias."""
    translation_m: float = 0.03
    rotation_deg: float = 0.3
    yaw_bias_deg: float = 0.15


def drifting_odometry(poses: np.ndarray, noise: OdometryNoise, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(steps (N-1, 4, 4) noisy relative motions inv(P_i) P_{i+1}, trajectory (N, 4, 4) chained from P_0)."""
    poses = np.asarray(poses, dtype=np.float64)
    rng = np.random.default_rng(seed)
    truth = invert_se3(poses[:-1]) @ poses[1:]
    n_steps = len(truth)
    perturb = np.zeros((n_steps, 6))
    perturb[:, :3] = rng.normal(0.0, noise.translation_m, (n_steps, 3))
    perturb[:, 3:] = rng.normal(0.0, math.radians(noise.rotation_deg), (n_steps, 3))
    perturb[:, 5] += math.radians(noise.yaw_bias_deg)  # a biased gyro: the error grows with distance
    steps = truth @ xyzrpy_to_se3(perturb)
    trajectory = np.empty_like(poses)
    trajectory[0] = poses[0]
    for i, step in enumerate(steps):
        trajectory[i + 1] = trajectory[i] @ step
    return steps, trajectory


def _pose3(matrix: np.ndarray):
    import gtsam

    return gtsam.Pose3(np.asarray(matrix, dtype=np.float64))


def loop_closure_factors(g2o_path: Path, robust_kernel: str, kernel_width: float) -> list:
    """The g2o file's BetweenFactorPose3 (information from the file), each under a robust kernel
    ('none' keeps the plain Gaussian)."""
    import gtsam

    if not Path(g2o_path).is_file():
        raise PipelineError("no loop_closures.g2o (the export stage has not finished)", where=g2o_path)
    graph, _ = gtsam.readG2o(str(g2o_path), True)
    kernels = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}
    factors = []
    for i in range(graph.size()):
        factor = graph.at(i)
        if not isinstance(factor, gtsam.BetweenFactorPose3):
            continue  # readG2o adds no priors; anything else is not a closure
        model = factor.noiseModel()
        if robust_kernel != "none":
            model = gtsam.noiseModel.Robust.Create(kernels[robust_kernel].Create(kernel_width), model)
        first, second = factor.keys()
        factors.append(gtsam.BetweenFactorPose3(first, second, factor.measured(), model))
    return factors


def optimise(odometry_steps: np.ndarray, initial: np.ndarray, closures: list, noise: OdometryNoise) -> np.ndarray:
    """Levenberg-Marquardt over odometry chain + closures, frame 0 fixed at its initial pose; (N, 4, 4)."""
    import gtsam

    n = len(initial)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(0, _pose3(initial[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    # Pose3 tangent order is (rotation, translation)
    sigmas = np.r_[np.full(3, math.radians(max(noise.rotation_deg, 1e-3))), np.full(3, max(noise.translation_m, 1e-4))]
    odometry_model = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    for i, step in enumerate(odometry_steps):
        graph.add(gtsam.BetweenFactorPose3(i, i + 1, _pose3(step), odometry_model))
    for factor in closures:
        first, second = factor.keys()
        if max(first, second) >= n:
            raise PipelineError(f"loop closure {first}-{second} refers to a frame beyond the {n} frames of the run")
        graph.add(factor)
    values = gtsam.Values()
    for i, pose in enumerate(initial):
        values.insert(i, _pose3(pose))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    return np.stack([result.atPose3(i).matrix() for i in range(n)])


def downstream_check(run_dir: Path, noise: OdometryNoise | None = None, seed: int = 0,
                     robust_kernel: str = "cauchy", kernel_width: float = 1.0) -> dict:
    """ATE of the drifting odometry before and after adding the run's loop closures (and, for
    reference, after adding them without the robust kernel)."""
    noise = noise or OdometryNoise()
    run_dir = Path(run_dir)
    truth_path = run_dir / "export" / "trajectory.npy"
    if not truth_path.is_file():
        raise PipelineError("no export/trajectory.npy: the downstream check needs a run on a dataset with "
                            "ground-truth poses", where=run_dir)
    truth = np.load(truth_path)
    steps, drifting = drifting_odometry(truth, noise, seed)
    g2o = run_dir / "export" / "loop_closures.g2o"
    closures = loop_closure_factors(g2o, robust_kernel, kernel_width)
    started = time.perf_counter()
    optimised = optimise(steps, drifting, closures, noise)
    seconds = time.perf_counter() - started
    plain = optimise(steps, drifting, loop_closure_factors(g2o, "none", kernel_width), noise)
    return {"frames": int(len(truth)), "loop_closures": len(closures), "seed": seed, "noise": asdict(noise),
            "robust_kernel": robust_kernel, "kernel_width": kernel_width,
            "ate_before_m": absolute_trajectory_error(drifting, truth),
            "ate_after_m": absolute_trajectory_error(optimised, truth),
            "ate_after_without_robust_kernel_m": absolute_trajectory_error(plain, truth),
            "optimise_seconds": round(seconds, 3)}


def _cli(*args: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT, env=env,
                            capture_output=True, text=True)
    if result.returncode != 0:
        sys.exit(f"tfvpr-pipeline {' '.join(args)} failed:\n{result.stderr}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, help="an existing LiDAR run with ground truth (skips simulate + run)")
    parser.add_argument("--frames", type=int, default=500, help="simulated frames")
    parser.add_argument("--epochs", type=int, default=3, help="pipeline epochs")
    parser.add_argument("--seed", type=int, default=0, help="world seed and first odometry-noise seed")
    parser.add_argument("--odometry-draws", type=int, default=5, help="odometry noise draws (seeds seed, seed+1, ...)")
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/tfvpr-bench-downstream"),
                        help="where the simulated dataset and run go (reused when rerun)")
    parser.add_argument("--kernel", choices=("cauchy", "huber", "none"), default="cauchy")
    parser.add_argument("--kernel-width", type=float, default=1.0)
    parser.add_argument("--translation-noise", type=float, default=OdometryNoise.translation_m, help="m per step")
    parser.add_argument("--rotation-noise", type=float, default=OdometryNoise.rotation_deg, help="deg per step")
    parser.add_argument("--yaw-bias", type=float, default=OdometryNoise.yaw_bias_deg, help="deg per step")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "downstream.json")
    args = parser.parse_args()

    started = time.perf_counter()
    if args.run is None:
        data = args.workdir / f"lidar-{args.frames}-seed{args.seed}"
        run_dir = args.workdir / f"run-{args.frames}-seed{args.seed}-e{args.epochs}"
        if not (data / "poses.txt").is_file():
            _cli("simulate", str(data), "--frames", str(args.frames), "--seed", str(args.seed), "--quiet")
        _cli("run", str(data), "--out", str(run_dir), "--epochs", str(args.epochs), "--seed", str(args.seed),
             "--quiet")
    else:
        run_dir = args.run
    pipeline_seconds = time.perf_counter() - started
    noise = OdometryNoise(args.translation_noise, args.rotation_noise, args.yaw_bias)
    draws = [downstream_check(run_dir, noise, args.seed + d, args.kernel, args.kernel_width)
             for d in range(args.odometry_draws)]
    metrics_path = run_dir / "report" / "metrics.json"
    verified = json.loads(metrics_path.read_text())["edges"]["verified"] if metrics_path.is_file() else None
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    keys = ("ate_before_m", "ate_after_m", "ate_after_without_robust_kernel_m")
    report = {"run": str(run_dir), "epochs": args.epochs if args.run is None else None,
              **{k: v for k, v in draws[0].items() if k not in keys + ("seed",)},
              "verified_edges_vs_ground_truth": verified,
              "mean": {k: float(np.mean([d[k] for d in draws])) for k in keys},
              "draws": [{"seed": d["seed"], **{k: d[k] for k in keys}} for d in draws],
              # wall time of simulate + run in this invocation: a few seconds when the cache was reused
              "simulate_and_run_seconds": round(pipeline_seconds, 1),
              "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                          "load_average_at_end": [round(x, 2) for x in load] if load else None}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
