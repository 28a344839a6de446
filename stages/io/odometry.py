"""The odometry of a run: the dataset's own, or the chained registrations of consecutive frames.

Read by consistency (the pose graph's odometry factors) and expand (closure propagation)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from schemas.errors import ConfigError
from stages.geometry.posegraph import chain_odometry, relative_to_first

PLANAR_Z_TOLERANCE = 1e-3  # metres of z spread below which verification clouds count as 2D scans


def planar_scans(frames_dir: Path) -> bool:
    """All verification points at one height: a 2D laser (x, y, yaw are all there is to estimate)."""
    path = frames_dir / "verify_xyz.f32"
    if not path.is_file() or path.stat().st_size == 0:
        return False
    z = np.memmap(path, dtype=np.float32, mode="r").reshape(-1, 3)[:, 2]
    return float(z.max() - z.min()) < PLANAR_Z_TOLERANCE


def equals_ground_truth(odometry: np.ndarray, truth: np.ndarray) -> bool:
    """The odometry (in the first frame's coordinates) is the ground-truth trajectory (in any)."""
    truth = relative_to_first(truth)
    return truth.shape == odometry.shape and bool(np.allclose(truth, odometry, atol=1e-6))


def odometry_of(choice: str, frames_dir: Path, calibration: Path | None, runs: np.ndarray, min_fitness: float = 0.0
                ) -> tuple[np.ndarray, str, np.ndarray]:
    """(poses (N,4,4) in the first frame's coordinates, source name, (N,) frames without a registration).

    choice auto: the dataset's odometry, unless it equals the dataset's ground truth and calibrate
    registered consecutive frames: then the chained registrations (source "registrations").

    3D LiDAR registrations below min_fitness are left out: ICP reports the pose it ended at even when
    little of the scan overlaps, and one such step turns the rest of the chain (2D laser links below
    their floor are marked failed by calibrate already)."""
    n = len(runs)
    dataset_file = frames_dir / "odometry.npy"
    if choice in ("auto", "dataset") and dataset_file.is_file():
        odometry = relative_to_first(np.load(dataset_file))
        registered = calibration is not None and (calibration / "temporal_checks.parquet").is_file()
        truth = frames_dir / "poses.npy"
        if not (choice == "auto" and registered and truth.is_file() and equals_ground_truth(odometry, np.load(truth))):
            return odometry, "dataset", np.zeros(n, dtype=bool)
        # auto: odometry that is the ground truth (a corrected CARMEN log) would check the closures against
        # the answer and predict propagated pairs from it; the chained registrations are what the run knows
    if choice == "dataset":
        raise ConfigError("consistency.odometry = \"dataset\" but the dataset has no odometry (CARMEN odometry, "
                          "odometry.txt or a ROS bag's odometry topic)", where="consistency.odometry")
    if calibration is None or not (calibration / "temporal_checks.parquet").is_file():
        raise ConfigError("no odometry: the dataset has none and calibrate did not register consecutive frames",
                          where="consistency.odometry")
    checks = pq.read_table(calibration / "temporal_checks.parquet")
    rel = np.array(checks.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    ok = checks.column("ok").to_numpy(zero_copy_only=False).astype(bool)
    lidar = json.loads((frames_dir / "meta.json").read_text())["modality"] == "lidar" and not planar_scans(frames_dir)
    if lidar:
        ok &= checks.column("score").to_numpy(zero_copy_only=False) >= min_fitness
    poses, gaps = chain_odometry(n, checks.column("src").to_numpy(), checks.column("dst").to_numpy(), rel, ok,
                                 runs=runs, max_gap=n)  # calibrate registered pairs up to temporal.window apart
    return poses, "registrations", gaps


def predicted_steps(source: str, calibration: Path | None, n: int) -> np.ndarray | None:
    """(N,) int8: the kind of the step into each frame (link_reasons.step_kinds): a consecutive-scan link that calibrate
    predicted (verify.link_predict_min_fit) or bridged (verify.link_bridge) rather than registered, when the
    odometry (odometry_of's source) is the chained registrations, else None; the pose graph gives those steps
    a guess's noise (posegraph.guess_sigmas)."""
    from stages.geometry.link_reasons import step_kinds

    path = None if calibration is None else calibration / "temporal_checks.parquet"
    if source != "registrations" or path is None or not path.is_file():
        return None
    out = np.zeros(n, dtype=np.int8)
    checks = pq.read_table(path)
    if "reason" not in checks.schema.names:
        return out
    out[checks.column("dst").to_numpy()] = step_kinds(checks)
    return out
