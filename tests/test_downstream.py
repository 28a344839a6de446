"""Downstream use of the exported loop closures: GTSAM loads RUN/export/loop_closures.g2o, optimises it with a
drifting simulated odometry under a robust kernel, and the absolute trajectory error drops (bench/downstream_gtsam.py
runs the same check on a bigger run)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from bench.downstream_gtsam import OdometryNoise, downstream_check, drifting_odometry
from schemas.errors import PipelineError
from stages.evaluation.metrics import absolute_trajectory_error


@pytest.fixture(scope="module")
def lidar_run(small_lidar_run):
    return small_lidar_run  # the session's small run (tests/conftest.py)


def test_drifting_odometry_is_exact_without_noise_and_drifts_with_it(lidar_run):
    truth = np.load(lidar_run / "export" / "trajectory.npy")
    steps, exact = drifting_odometry(truth, OdometryNoise(0.0, 0.0, 0.0), seed=0)
    assert steps.shape == (len(truth) - 1, 4, 4)
    assert np.allclose(exact, truth, atol=1e-9)
    _, drifting = drifting_odometry(truth, OdometryNoise(), seed=0)
    _, again = drifting_odometry(truth, OdometryNoise(), seed=0)
    assert np.array_equal(drifting, again), "seeded"
    assert absolute_trajectory_error(drifting, truth) > 0.3
    first, last = np.linalg.norm(drifting[:, :3, 3] - truth[:, :3, 3], axis=1)[[10, -1]]
    assert last > first, "the error accumulates"


def test_loop_closures_reduce_the_trajectory_error(lidar_run):
    ratios = []
    for seed in range(5):  # several odometry draws: one lucky draw proves nothing
        result = downstream_check(lidar_run, seed=seed)
        assert result["loop_closures"] > 0, "the small run exported no loop closure"
        assert result["ate_after_m"] < result["ate_before_m"], result
        ratios.append(result["ate_after_m"] / result["ate_before_m"])
    assert np.mean(ratios) < 0.8, ratios


def test_the_robust_kernel_contains_a_false_loop_closure(lidar_run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(lidar_run / "export", copy / "export")
    # a confident closure between the two frames farthest apart, measured as "same place, same heading"
    positions = np.load(lidar_run / "export" / "trajectory.npy")[:, :3, 3]
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    first, second = sorted(np.unravel_index(np.argmax(distance), distance.shape))
    assert distance[first, second] > 20
    info = " ".join("100" if i in (0, 6, 11, 15, 18, 20) else "0" for i in range(21))  # diagonal of the upper triangle
    with open(copy / "export" / "loop_closures.g2o", "a") as g2o:
        g2o.write(f"EDGE_SE3:QUAT {first} {second} 0 0 0 0 0 0 1 {info}\n")
    robust = downstream_check(copy, seed=0, robust_kernel="cauchy")
    assert robust["loop_closures"] == downstream_check(lidar_run, seed=0)["loop_closures"] + 1
    assert robust["ate_after_m"] < robust["ate_before_m"]
    assert robust["ate_after_m"] < 0.5 * robust["ate_after_without_robust_kernel_m"], robust


def test_a_run_without_ground_truth_is_refused(lidar_run, tmp_path):
    (tmp_path / "run" / "export").mkdir(parents=True)
    shutil.copy2(lidar_run / "export" / "loop_closures.g2o", tmp_path / "run" / "export")
    with pytest.raises(PipelineError, match="ground-truth poses"):
        downstream_check(tmp_path / "run")
