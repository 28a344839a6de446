"""The simulator: dataset layout, determinism, revisits, LiDAR realism, panorama convention and texture."""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from schemas.errors import DatasetError, PipelineError
from stages.sim import dataset as sim_dataset, drive as sim_drive, render as sim_render, world as sim_world


def _yaw_pose(x: float, y: float, yaw: float, z: float = sim_world.SENSOR_HEIGHT_M) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:3, 3] = (x, y, z)
    return pose


def _read_poses(path: Path) -> np.ndarray:
    rows = np.loadtxt(path, ndmin=2)
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def _revisit_pairs(poses: np.ndarray, min_gap: int = 30, radius: float = 3.0):
    xy = poses[:, :2, 3]
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    idx = np.arange(len(poses))
    close = np.linalg.norm(xy[:, None] - xy[None], axis=2) < radius
    i, j = np.nonzero(close & (idx[None] - idx[:, None] > min_gap))
    dyaw = np.abs((yaw[i] - yaw[j] + np.pi) % (2 * np.pi) - np.pi)
    return i, j, np.degrees(dyaw)


@pytest.fixture(scope="module")
def town():
    world = sim_world.build_world(0, sim_world.world_extent_for(300))
    return world, sim_drive.simulate_trajectory(world, 300, 0)


# --- dataset layout -------------------------------------------------------------------------------

def test_lidar_dataset_layout_counts_and_rigid_poses(tmp_path):
    out = sim_dataset.simulate_dataset(tmp_path / "ds", "lidar", 60, 3, lidar_beams=16, lidar_azimuth_steps=360)
    meta = tomllib.loads((out / "dataset.toml").read_text())
    assert meta["dataset"]["modality"] == "lidar"
    assert meta["sensor"]["simulated"] is True and meta["sensor"]["beams"] == 16 and meta["sensor"]["seed"] == 3
    scans = sorted((out / "scans").glob("*.bin"))
    assert [p.name for p in scans[:2]] == ["000000.bin", "000001.bin"] and len(scans) == 60
    for p in scans[:5]:
        pts = np.fromfile(p, dtype="<f4").reshape(-1, 4)
        assert pts.shape[0] > 1000 and np.all(np.isfinite(pts))
    poses = _read_poses(out / "poses.txt")
    assert poses.shape == (60, 4, 4)
    R = poses[:, :3, :3]
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-7)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-7)
    assert np.allclose(poses[:, 2, 3], sim_world.SENSOR_HEIGHT_M)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert 0.7 < steps.min() and steps.max() < 1.3 and abs(steps.mean() - 1.0) < 0.1
    stamps = np.loadtxt(out / "timestamps.txt")
    assert stamps.shape == (60,) and np.all(np.diff(stamps) > 0)


def test_panorama_dataset_writes_rgb_pngs_matching_the_renderer(tmp_path):
    import cv2

    out = sim_dataset.simulate_dataset(tmp_path / "pano", "panorama", 6, 5, panorama_height=64, panorama_width=256)
    meta = tomllib.loads((out / "dataset.toml").read_text())
    assert meta["dataset"]["modality"] == "panorama" and meta["sensor"]["resolution"] == [64, 256]
    images = sorted((out / "images").glob("*.png"))
    assert len(images) == 6 and not (out / "scans").exists()
    # poses.txt is the trajectory of the world the images were rendered from, and the PNG is RGB on disk
    world = sim_world.build_world(5, sim_world.world_extent_for(6))
    poses = _read_poses(out / "poses.txt")
    assert np.allclose(poses, sim_drive.simulate_trajectory(world, 6, 5), atol=1e-6)
    on_disk = cv2.imread(str(images[3]), cv2.IMREAD_COLOR)[:, :, ::-1]
    rendered = sim_render.render_panorama(world, sim_drive.simulate_trajectory(world, 6, 5)[3], 64, 256)
    assert on_disk.shape == (64, 256, 3)
    assert np.mean(on_disk != rendered) < 0.002


def test_same_seed_gives_byte_identical_files_and_another_seed_differs(tmp_path):
    kw = dict(lidar_beams=8, lidar_azimuth_steps=180)
    a = sim_dataset.simulate_dataset(tmp_path / "a", "lidar", 12, 7, **kw)
    b = sim_dataset.simulate_dataset(tmp_path / "b", "lidar", 12, 7, **kw)
    c = sim_dataset.simulate_dataset(tmp_path / "c", "lidar", 12, 8, **kw)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 12 + 3
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "poses.txt").read_bytes() != (c / "poses.txt").read_bytes()
    assert (a / "scans/000005.bin").read_bytes() != (c / "scans/000005.bin").read_bytes()


def test_refuses_non_empty_folder_and_bad_arguments(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("precious")
    with pytest.raises(DatasetError) as err:
        sim_dataset.simulate_dataset(tmp_path / "full", "lidar", 10, 0)
    assert err.value.where == str(tmp_path / "full")
    assert (tmp_path / "full" / "keep.txt").read_text() == "precious"
    with pytest.raises(PipelineError, match="modality"):
        sim_dataset.simulate_dataset(tmp_path / "x", "sonar", 10, 0)
    with pytest.raises(PipelineError, match="n_frames"):
        sim_dataset.simulate_dataset(tmp_path / "y", "lidar", 1, 0)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_progress_callable_wraps_the_frame_loop(tmp_path):
    seen = {}

    def progress(iterable, total, desc):
        seen.update(total=total, desc=desc)
        for item in iterable:
            seen["count"] = seen.get("count", 0) + 1
            yield item

    sim_dataset.simulate_dataset(tmp_path / "p", "lidar", 5, 1, lidar_beams=4, lidar_azimuth_steps=90, progress=progress)
    assert seen == {"total": 5, "desc": "simulate lidar", "count": 5}


# --- trajectory -------------------------------------------------------------------------------------

def test_trajectory_revisits_in_both_directions_after_exploring():
    n = 500
    poses = sim_drive.simulate_trajectory(sim_world.build_world(0, sim_world.world_extent_for(n)), n, 0)
    i, j, dyaw = _revisit_pairs(poses)
    assert np.sum(dyaw > 90) > 50, "no opposite-direction revisits"
    assert np.sum(dyaw < 45) > 50, "no same-direction revisits"
    revisiting = np.zeros(n, bool)
    revisiting[j] = True
    # the first ~45 % explore (crossing an earlier intersection counts as a revisit), the rest revisits
    assert revisiting[: int(0.4 * n)].mean() < 0.25
    assert revisiting[n // 2:].mean() > 0.6
    crossing = (dyaw > 60) & (dyaw < 120)
    assert np.sum(crossing) > 0


def test_short_drive_still_revisits_and_long_drive_gets_a_bigger_town():
    poses = sim_drive.simulate_trajectory(sim_world.build_world(2, sim_world.world_extent_for(100)), 100, 2)
    _, _, dyaw = _revisit_pairs(poses)
    assert np.sum(dyaw > 90) > 0
    assert sim_world.world_extent_for(4000) > 4 * sim_world.world_extent_for(300)
    long = sim_drive.simulate_trajectory(sim_world.build_world(1, sim_world.world_extent_for(4000)), 4000, 1)
    span = long[:, :2, 3].max(axis=0) - long[:, :2, 3].min(axis=0)
    assert span.min() > 150.0
    steps = np.linalg.norm(np.diff(long[:, :3, 3], axis=0), axis=1)
    assert 0.7 < steps.min() and steps.max() < 1.3


# --- LiDAR ------------------------------------------------------------------------------------------

def test_lidar_scan_is_360_noisy_bounded_and_has_dropout(town):
    world, poses = town
    pose = poses[40]
    clean = sim_render.render_lidar(world, pose, range_noise_m=0.0, dropout=0.0, seed=1)
    noisy = sim_render.render_lidar(world, pose, dropout=0.0, seed=1)
    dropped = sim_render.render_lidar(world, pose, seed=1)
    assert clean.dtype == np.float32 and clean.shape[1] == 4
    x, y = clean[:, 0], clean[:, 1]
    for qx, qy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        assert np.sum((qx * x > 1) & (qy * y > 1)) > 200
    r_clean = np.linalg.norm(clean[:, :3], axis=1)
    assert r_clean.max() <= 80.0 + 1e-3
    assert clean.shape[0] < 32 * 720  # upper beams see sky: no returns there
    assert np.any(np.abs(clean[:, 2] + sim_world.SENSOR_HEIGHT_M) < 0.05)  # ground hits below the sensor
    dr = np.linalg.norm(noisy[:, :3], axis=1) - r_clean
    assert noisy.shape == clean.shape and 0.015 < dr.std() < 0.025
    assert 0.9 < dropped.shape[0] / clean.shape[0] < 0.99
    inten = clean[:, 3]
    assert inten.min() >= 0 and inten.max() <= 1 and inten.std() > 0.02
    assert np.array_equal(dropped, sim_render.render_lidar(world, pose, seed=1))


# --- panorama ---------------------------------------------------------------------------------------

def _box_world(boxes: list[tuple]) -> sim_world.World:
    """A tiny world: ground plus coloured boxes (xmin, ymin, zmin, xmax, ymax, zmax, rgb)."""
    mb = sim_world._MeshBuilder()
    ground = mb.material([0.3, 0.3, 0.3], 0.1, sim_world.P_GROUND)
    mb.quads.append((np.array([[-500, -500, 0], [500, -500, 0], [500, 500, 0], [-500, 500, 0]], float),
                     np.array([[0, 1, 2], [0, 2, 3]]), np.array([ground, ground], np.int32)))
    for *b, rgb in boxes:
        mb.box(*b, mb.material(rgb, 0.5, sim_world.P_CAR))
    return sim_world._finish_world(mb, 0, 40.0, [-100.0, 100.0], [-100.0, 100.0], [4.0, 4.0], [4.0, 4.0])


def test_panorama_column_convention_forward_is_centre_left_is_quarter():
    # red box ahead (+x), green box to the left (+y), nothing behind
    world = _box_world([(6, -2, 0, 7, 2, 4, (1.0, 0.0, 0.0)), (-2, 6, 0, 2, 7, 4, (0.0, 1.0, 0.0))])
    H, W = 64, 256
    img = sim_render.render_panorama(world, _yaw_pose(0, 0, 0.0), H, W).astype(int)
    mid = H // 2 - 4  # a row slightly above the horizon
    red = lambda px: px[0] > 2 * px[1] + 20 and px[0] > 2 * px[2] + 20  # noqa: E731
    green = lambda px: px[1] > 2 * px[0] + 20 and px[1] > 2 * px[2] + 20  # noqa: E731
    assert red(img[mid, W // 2]) and green(img[mid, W // 4])
    assert not red(img[mid, 0]) and not green(img[mid, 3 * W // 4])
    assert img[0, :, 2].min() > img[0, :, 0].max()  # top row is sky (blue)
    assert abs(img[-1, :, 0].astype(float).mean() - img[-1, :, 2].mean()) < 20  # bottom row is grey ground


def test_panorama_yaw_by_90_deg_is_a_roll_by_quarter_width(town):
    world, poses = town
    H, W = 128, 512
    pose = poses[120]
    turned = pose @ _yaw_pose(0, 0, math.pi / 2, z=0.0)  # sensor turned left by +90 deg in place
    a = sim_render.render_panorama(world, pose, H, W)
    b = sim_render.render_panorama(world, turned, H, W)
    mismatch = np.mean(np.any(b != np.roll(a, W // 4, axis=1), axis=2))
    wrong_way = np.mean(np.any(b != np.roll(a, -W // 4, axis=1), axis=2))
    assert mismatch < 0.01 and wrong_way > 0.3


def test_panorama_is_textured_enough_for_orb(town):
    import cv2

    world, poses = town
    img = sim_render.render_panorama(world, poses[200], 128, 512)
    assert img.dtype == np.uint8 and img.shape == (128, 512, 3)
    keypoints = cv2.ORB_create(nfeatures=2000).detect(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), None)
    assert len(keypoints) > 300
    # different places look different
    other = sim_render.render_panorama(world, poses[10], 128, 512)
    assert np.mean(np.abs(img.astype(int) - other.astype(int))) > 10


# --- panoramas under changing light (issue 13 item 3) -------------------------------------------------


def test_lighting_changes_exposure_white_balance_and_casts_shadows(town):
    world, poses = town
    pose = poses[10]
    flat = sim_render.Lighting(shadows=False)
    base = sim_render.render_panorama(world, pose, 64, 256, lighting=flat).astype(np.float64)
    dim = sim_render.render_panorama(world, pose, 64, 256, lighting=sim_render.Lighting(exposure=0.5, shadows=False))
    assert abs(dim.mean() - 0.5 * base.mean()) < 1.0  # a gain on the linear image (rounding aside)
    warm = sim_render.render_panorama(world, pose, 64, 256,
                                      lighting=sim_render.Lighting(white_balance=(1.1, 1.0, 0.8), shadows=False))
    assert warm[..., 0].mean() > base[..., 0].mean() and warm[..., 2].mean() < base[..., 2].mean()
    low_sun = sim_render.Lighting(sun_elevation_rad=math.radians(20), shadows=True)
    lit = sim_render.render_panorama(world, pose, 64, 256, lighting=sim_render.Lighting(
        sun_elevation_rad=math.radians(20), shadows=False)).astype(np.int64)
    shaded = sim_render.render_panorama(world, pose, 64, 256, lighting=low_sun).astype(np.int64)
    assert (shaded <= lit).all()  # a shadow only takes the direct light away
    assert (shaded.sum(axis=2) < lit.sum(axis=2)).mean() > 0.05  # and a low sun casts plenty of them


def test_panorama_route_dataset_changes_light_between_blocks(tmp_path):
    out = sim_dataset.simulate_route_dataset(tmp_path / "d", "reverse", 130, 0, modality="panorama",
                                             panorama_height=16, panorama_width=64)
    meta = tomllib.loads((out / "dataset.toml").read_text())
    assert meta["dataset"]["modality"] == "panorama" and meta["sensor"]["lighting_changes_every_frames"] == 120
    images = sorted((out / "images").glob("*.png"))
    assert len(images) == 130 and _read_poses(out / "poses.txt").shape == (130, 4, 4)
    import cv2

    means = [cv2.imread(str(images[i])).reshape(-1, 3).mean(axis=0) for i in (100, 118, 121, 128)]
    within = np.abs(means[0] - means[1]).sum()  # consecutive frames of one block: same light
    across = np.abs(means[2] - means[1]).sum()  # the next block's light
    assert across > 3 * within, (within, across)
