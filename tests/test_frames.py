"""Per-frame preprocessing: fixed-size network clouds, verification clouds + normals, panorama inputs."""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from stages.io.frames import (IMAGENET_MEAN, IMAGENET_STD, cloud_for_verification, cloud_network_input,
                           panorama_gray, panorama_network_input)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def yaw_matrix(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def street(seed: int = 0, m: int = 20000) -> np.ndarray:
    """A LiDAR-like cloud: dense ground near the sensor, sparse far walls."""
    rng = np.random.default_rng(seed)
    r = rng.exponential(6.0, m) + 0.5
    a = rng.uniform(-np.pi, np.pi, m)
    pts = np.stack([r * np.cos(a), r * np.sin(a), np.full(m, -1.7)], axis=1)
    wall = np.stack([rng.uniform(-40, 40, m // 10), np.full(m // 10, 8.0), rng.uniform(-1.7, 3, m // 10)], axis=1)
    return np.concatenate([pts, wall]).astype(np.float32)


# ---------------------------------------------------------------------------------------- network input

@pytest.mark.parametrize("m", [0, 1, 7, 256, 5000])
def test_network_input_has_exactly_n_points(m):
    pts = street(m=max(m, 1))[:m]
    out = cloud_network_input(pts, 256, 0.0, 100.0, seed=1)
    assert out.shape == (256, 3) and out.dtype == np.float32
    if m == 0:
        assert not out.any()


def test_network_input_crops_range_and_scales():
    pts = street()
    out = cloud_network_input(pts, 1024, 2.0, 30.0, seed=0)
    r = np.linalg.norm(out, axis=1) * 30.0
    assert r.min() >= 2.0 - 1e-4 and r.max() <= 30.0 + 1e-4
    # every output point is an input point scaled by 1 / max_range (no re-centring)
    scaled = {tuple(np.round(p, 4)) for p in pts / 30.0}
    assert all(tuple(np.round(p, 4)) in scaled for p in out[:50])
    far_only = cloud_network_input(np.array([[500.0, 0, 0]], np.float32), 16, 0.0, 30.0, seed=0)
    assert not far_only.any()  # nothing in range -> zeros


def test_network_input_few_points_repeats_all_of_them():
    pts = np.array([[1, 0, 0], [0, 2, 0], [0, 0, 3]], np.float32)
    out = cloud_network_input(pts, 10, 0.0, 10.0, seed=3)
    assert {tuple(p) for p in np.round(out * 10, 5)} == {tuple(p) for p in pts}


def test_network_input_deterministic_per_seed():
    pts = street()
    a = cloud_network_input(pts, 512, 0.5, 50.0, seed=7)
    b = cloud_network_input(pts, 512, 0.5, 50.0, seed=7)
    c = cloud_network_input(pts, 512, 0.5, 50.0, seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_network_input_spreads_points_better_than_uniform_sampling():
    pts = street()
    r = np.linalg.norm(pts[:, :2], axis=1)
    far_share_input = float((r > 15).mean())
    out = cloud_network_input(pts, 1024, 0.0, 60.0, seed=0)
    far_share_out = float((np.linalg.norm(out[:, :2] * 60, axis=1) > 15).mean())
    assert far_share_out > 2 * far_share_input, (far_share_input, far_share_out)


def test_network_input_yaw_is_an_exact_heading_change_when_all_points_kept():
    pts = street(m=300)
    rot = yaw_matrix(1.1)
    a = cloud_network_input(pts, 1024, 0.0, 80.0, seed=5)
    b = cloud_network_input((pts.astype(np.float64) @ rot.T).astype(np.float32), 1024, 0.0, 80.0, seed=5)
    np.testing.assert_allclose(a @ rot.T.astype(np.float32), b, atol=1e-5)


def test_network_input_drops_non_finite_and_checks_arguments():
    pts = street(m=100)
    pts[0] = np.nan
    assert np.isfinite(cloud_network_input(pts, 64, 0.0, 50.0, seed=0)).all()
    with pytest.raises(ValueError):
        cloud_network_input(pts, 0, 0.0, 50.0, seed=0)
    with pytest.raises(ValueError):
        cloud_network_input(pts, 10, 5.0, 1.0, seed=0)


def test_network_input_on_real_kitti_scan_is_fast():
    scan = SHARED / "kitti00_scans" / "000000.bin"
    if not scan.is_file():
        pytest.skip(f"real data not present at {scan}")
    pts = np.fromfile(scan, np.float32).reshape(-1, 4)[:, :3]
    t0 = time.perf_counter()
    out = cloud_network_input(pts, 4096, 1.0, 80.0, seed=0)
    elapsed = time.perf_counter() - t0
    assert out.shape == (4096, 3) and len(np.unique(out, axis=0)) == 4096  # no repeats with 124k inputs
    assert elapsed < 1.0, elapsed


# ---------------------------------------------------------------------------------------- verification cloud

def test_verification_cloud_3d_normals_face_the_sensor():
    rng = np.random.default_rng(0)
    g = rng.uniform(-10, 10, (4000, 2))
    ground = np.c_[g, np.full(len(g), -1.7)]
    w = rng.uniform(-10, 10, (2000, 2))
    wall = np.c_[np.full(len(w), 6.0), w[:, 0], w[:, 1] * 0.2]  # plane x = 6
    pts = np.concatenate([ground, wall, [[100.0, 0, 0]]]).astype(np.float32)
    xyz, normals = cloud_for_verification(pts, 0.5, 50.0, 1.5, 30)
    assert xyz.dtype == normals.dtype == np.float32 and xyz.shape == normals.shape
    assert len(xyz) < len(pts) and np.linalg.norm(xyz, axis=1).max() <= 50.0
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4)
    assert np.all(np.einsum("ij,ij->i", normals, -xyz) >= -1e-6)  # oriented towards the origin
    on_ground = np.abs(xyz[:, 2] + 1.7) < 1e-3
    on_wall = (np.abs(xyz[:, 0] - 6.0) < 1e-3) & (np.abs(xyz[:, 2] + 1.7) > 0.5)
    assert np.median(normals[on_ground, 2]) > 0.99
    assert np.median(normals[on_wall, 0]) < -0.99


def room_scan(pose_xy=(0.0, 0.0), yaw=0.0, n=360) -> np.ndarray:
    """Ray-cast a 2D scan (z = 0) of an L-shaped room with a pillar, seen from a pose."""
    segs = [((-4, -3), (6, -3)), ((6, -3), (6, 1)), ((6, 1), (2, 1)), ((2, 1), (2, 4)), ((2, 4), (-4, 4)),
            ((-4, 4), (-4, -3)), ((0, 0), (0.6, 0)), ((0.6, 0), (0.6, 0.6)), ((0.6, 0.6), (0, 0.6)),
            ((0, 0.6), (0, 0))]
    ox, oy = pose_xy
    pts = []
    for a in np.linspace(-np.pi, np.pi, n, endpoint=False):
        d = np.array([math.cos(a + yaw), math.sin(a + yaw)])
        best = np.inf
        for (x1, y1), (x2, y2) in segs:
            e = np.array([x2 - x1, y2 - y1])
            m = np.array([[d[0], -e[0]], [d[1], -e[1]]])
            if abs(np.linalg.det(m)) < 1e-12:
                continue
            t, s = np.linalg.solve(m, [x1 - ox, y1 - oy])
            if t > 1e-6 and 0 <= s <= 1:
                best = min(best, t)
        pts.append([best * math.cos(a), best * math.sin(a), 0.0])
    return np.asarray(pts, np.float32)


def test_verification_cloud_2d_normals_in_plane_and_icp_works():
    import open3d as o3d

    ref = room_scan((-1.0, -1.0), 0.0)
    xyz, normals = cloud_for_verification(ref, 0.05, 30.0, 0.5, 20)
    assert np.all(xyz[:, 2] == 0) and np.all(normals[:, 2] == 0)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", normals, -xyz) >= -1e-6)
    # the wall y = -3 is 2 m to the right of the sensor at y = -1: its normal points +y (to the sensor)
    wall = np.abs(xyz[:, 1] + 2.0) < 1e-3
    assert wall.sum() > 10 and np.median(normals[wall, 1]) > 0.99

    # point-to-plane ICP with these normals recovers a planar motion (x, y, yaw)
    moved = room_scan((-0.7, -1.2), 0.12)
    src, src_n = cloud_for_verification(moved, 0.05, 30.0, 0.5, 20)
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    tgt.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    srcc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src.astype(np.float64)))
    res = o3d.pipelines.registration.registration_icp(
        srcc, tgt, 0.5, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60))
    t = res.transformation
    assert np.isfinite(t).all()
    assert abs(math.atan2(t[1, 0], t[0, 0]) - 0.12) < 0.01
    # frame-j origin (-0.7,-1.2) seen from frame i at (-1,-1): (0.3, -0.2)
    np.testing.assert_allclose(t[:2, 3], [0.3, -0.2], atol=0.03)
    assert abs(t[2, 3]) < 1e-6


def test_verification_cloud_degenerate_inputs():
    empty = np.zeros((0, 3), np.float32)
    xyz, normals = cloud_for_verification(empty, 0.5, 50.0, 1.0, 20)
    assert xyz.shape == normals.shape == (0, 3)
    xyz, normals = cloud_for_verification(np.array([[3.0, 4.0, 0.0]], np.float32), 0.5, 50.0, 1.0, 20)
    np.testing.assert_allclose(normals, [[-0.6, -0.8, 0.0]], atol=1e-6)
    xyz, normals = cloud_for_verification(np.array([[3.0, 4.0, 1.0], [3.0, 4.0, 2.0]], np.float32),
                                          0.1, 50.0, 1.0, 20)
    assert len(xyz) == 2 and np.isfinite(normals).all()
    far = cloud_for_verification(np.array([[300.0, 0, 0]], np.float32), 0.5, 50.0, 1.0, 20)
    assert far[0].shape == (0, 3)


def test_verification_cloud_real_carmen_scan():
    log = SHARED / "carmen" / "fhw-corrected.log.gz"
    if not log.is_file():
        pytest.skip(f"real data not present at {log}")
    from stages.io.dataset import load_frame, open_dataset

    spec = open_dataset(log)
    xyz, normals = cloud_for_verification(load_frame(spec, 100), 0.05, 50.0, 0.5, 20)
    assert len(xyz) > 50 and np.all(normals[:, 2] == 0)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


# ---------------------------------------------------------------------------------------- panoramas

def test_panorama_network_input_layout_and_normalisation():
    img = np.zeros((64, 256, 3), np.uint8)
    img[..., 0] = 255  # red
    img[:, 100:104] = (0, 255, 0)  # a green pole at columns 100..103
    x = panorama_network_input(img, 16, 64)
    assert x.shape == (3, 16, 64) and x.dtype == np.float32
    np.testing.assert_allclose(x[0, 0, 0], (1 - IMAGENET_MEAN[0]) / IMAGENET_STD[0], rtol=1e-5)
    np.testing.assert_allclose(x[2, 0, 0], (0 - IMAGENET_MEAN[2]) / IMAGENET_STD[2], rtol=1e-5)
    assert int(np.argmax(x[1, 8])) == 25  # column 100 of 256 -> column 25 of 64: azimuth axis kept
    mean_img = np.broadcast_to((IMAGENET_MEAN * 255).round().astype(np.uint8), (8, 32, 3)).copy()
    assert np.abs(panorama_network_input(mean_img, 4, 16)).max() < 0.01


def test_panorama_network_input_roll_equivariant():
    img = np.random.default_rng(0).integers(0, 256, (64, 256, 3), dtype=np.uint8)
    base = panorama_network_input(img, 16, 64)
    for s in (1, 5, 40):  # a yaw turn of s output columns = 4*s source columns
        rolled = panorama_network_input(np.roll(img, 4 * s, axis=1), 16, 64)
        np.testing.assert_allclose(rolled, np.roll(base, s, axis=2), atol=1e-6)


def test_panorama_gray_keeps_aspect():
    img = np.zeros((100, 400, 3), np.uint8)
    img[..., 1] = 255
    g = panorama_gray(img, 200)
    assert g.shape == (50, 200) and g.dtype == np.uint8 and abs(int(g[10, 10]) - 150) <= 1  # 0.587*255
    assert panorama_gray(img, 800).shape == (200, 800)
    with pytest.raises(ValueError):
        panorama_gray(img.astype(np.float32), 100)
    with pytest.raises(ValueError):
        panorama_network_input(img[..., 0], 8, 16)
