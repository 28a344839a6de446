import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stages.geometry.scancontext import (ring_key, scan_context, scan_context_distance, scan_context_distances,
                                shift_to_yaw)


def rotate_z(points: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return (points @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T).astype(np.float32)


def street_cloud(seed: int = 0, count: int = 4000) -> np.ndarray:
    """An asymmetric scene: random blobs of varied height at random ranges and azimuths, plus ground."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-40, 40, size=(25, 2))
    heights = rng.uniform(0.5, 6.0, size=25)
    idx = rng.integers(0, 25, size=count)
    xy = centres[idx] + rng.normal(0, 1.0, size=(count, 2))
    z = rng.uniform(0, 1, size=count) * heights[idx] - 1.7
    ground = np.c_[rng.uniform(-30, 30, size=(1000, 2)), np.full(1000, -1.7)]
    return np.vstack([np.c_[xy, z], ground]).astype(np.float32)


def naive_distances(query: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    """Reference: an explicit loop over shifts and columns, straight from the Scan Context paper."""
    query, candidate = query.astype(np.float64), candidate.astype(np.float64)
    sectors = query.shape[1]
    out = np.ones(sectors)
    for shift in range(sectors):
        rolled = np.roll(candidate, shift, axis=1)
        cosines = [
            float(query[:, j] @ rolled[:, j]) / (np.linalg.norm(query[:, j]) * np.linalg.norm(rolled[:, j]))
            for j in range(sectors)
            if np.linalg.norm(query[:, j]) > 0 and np.linalg.norm(rolled[:, j]) > 0
        ]
        if cosines:
            out[shift] = 1.0 - float(np.mean(cosines))
    return out


def test_grid_cells_follow_ring_and_sector_convention():
    points = np.array([
        [-10.0, -1e-3, 0.0],  # azimuth just above -pi, range 10 -> ring 2 of 20 over 80 m, sector 0
        [10.0, 1e-3, 0.0],  # azimuth just above 0 -> sector 30
        [0.0, 30.0, 2.0],  # azimuth +pi/2 -> sector 45, ring 7, height z - zmin + 1 = 3
        [-50.0, 0.0, 0.0],  # azimuth exactly +pi belongs with -pi: sector 0, ring 12
        [100.0, 0.0, 5.0],  # beyond max_range: no cell, but it still is the cloud's highest point
    ], dtype=np.float32)
    grid = scan_context(points, rings=20, sectors=60, max_range=80.0)
    assert grid.shape == (20, 60) and grid.dtype == np.float32
    assert grid[2, 0] == 1.0 and grid[2, 30] == 1.0 and grid[7, 45] == 3.0 and grid[12, 0] == 1.0
    assert np.count_nonzero(grid) == 4


def test_flat_laser_scan_gives_occupancy_of_ones():
    rng = np.random.default_rng(1)
    points = np.c_[rng.uniform(-20, 20, size=(500, 2)), np.zeros(500)].astype(np.float32)
    grid = scan_context(points)
    assert set(np.unique(grid)) == {0.0, 1.0}


def test_cell_keeps_the_highest_point():
    points = np.array([[5.0, 0.1, -1.0], [5.1, 0.1, 0.5], [5.05, 0.12, 0.0]], dtype=np.float32)
    grid = scan_context(points)
    assert grid.max() == pytest.approx(2.5) and np.count_nonzero(grid) == 1


def test_empty_and_non_finite_clouds_give_empty_grids():
    assert not scan_context(np.zeros((0, 3), np.float32)).any()
    assert not scan_context(np.full((4, 3), np.nan, np.float32)).any()
    distance, shift = scan_context_distance(np.zeros((20, 60)), np.zeros((20, 60)))
    assert (distance, shift) == (1.0, 0)


def test_ring_key_is_rotation_invariant():
    grid = scan_context(street_cloud())
    key = ring_key(grid)
    assert key.shape == (20,) and key.dtype == np.float32
    np.testing.assert_allclose(ring_key(np.roll(grid, 17, axis=1)), key, rtol=1e-6)
    assert key.any()


def test_vectorised_distances_match_the_paper_loop():
    query = scan_context(street_cloud(0))
    candidate = scan_context(rotate_z(street_cloud(0), 1.0) + np.float32([1.0, 0.5, 0.0]))
    np.testing.assert_allclose(scan_context_distances(query, candidate), naive_distances(query, candidate),
                               atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 59))
def test_rolled_grid_is_found_at_the_inverse_shift(seed, roll):
    rng = np.random.default_rng(seed)
    grid = rng.uniform(0, 3, size=(20, 60)) * (rng.uniform(size=(20, 60)) < 0.4)
    distance, shift = scan_context_distance(grid, np.roll(grid, roll, axis=1))
    assert distance == pytest.approx(0.0, abs=1e-12)
    assert shift == (-roll) % 60


def test_shift_and_yaw_sign_agree_with_the_rotation_of_points():
    candidate = street_cloud(3)
    # The query sees every candidate point rotated by +30 deg: p_query = Rz(+30 deg) p_candidate.
    query = rotate_z(candidate, math.radians(30.0))
    distance, shift = scan_context_distance(scan_context(query), scan_context(candidate))
    assert shift == 5  # 30 deg / 6 deg per sector, counter-clockwise
    assert shift_to_yaw(shift, 60) == pytest.approx(math.radians(30.0))
    assert distance < 0.05
    # Swapping roles gives the inverse rotation.
    _, back = scan_context_distance(scan_context(candidate), scan_context(query))
    assert shift_to_yaw(back, 60) == pytest.approx(math.radians(-30.0))


@pytest.mark.parametrize("yaw_deg", [100.0, -171.0, 180.0, -45.5])
def test_recovered_yaw_is_within_half_a_sector(yaw_deg):
    candidate = street_cloud(4)
    query = rotate_z(candidate, math.radians(yaw_deg))
    _, shift = scan_context_distance(scan_context(query), scan_context(candidate))
    error = math.remainder(shift_to_yaw(shift, 60) - math.radians(yaw_deg), 2 * math.pi)
    assert abs(error) <= math.radians(3.0) + 1e-9


def test_shift_to_yaw_wraps_into_minus_pi_pi():
    assert shift_to_yaw(0, 60) == 0.0
    assert shift_to_yaw(30, 60) == pytest.approx(math.pi)  # +pi, not -pi
    assert shift_to_yaw(59, 60) == pytest.approx(-2 * math.pi / 60)
    assert shift_to_yaw(-1, 60) == pytest.approx(-2 * math.pi / 60)
    assert shift_to_yaw(61, 60) == pytest.approx(2 * math.pi / 60)


def test_a_different_place_is_farther_than_the_same_place_rotated():
    here = street_cloud(5)
    same_place, _ = scan_context_distance(scan_context(here), scan_context(rotate_z(here, 2.0)))
    elsewhere, _ = scan_context_distance(scan_context(here), scan_context(street_cloud(6)))
    assert same_place < 0.1 < elsewhere


def test_intensity_column_is_ignored_and_bad_shapes_refused():
    cloud = street_cloud(7)
    with_intensity = np.c_[cloud, np.ones(len(cloud), np.float32)]
    np.testing.assert_array_equal(scan_context(with_intensity), scan_context(cloud))
    with pytest.raises(ValueError):
        scan_context(cloud[:, :2])


def test_mismatched_grids_are_refused():
    with pytest.raises(ValueError):
        scan_context_distance(np.zeros((20, 60)), np.zeros((20, 30)))
