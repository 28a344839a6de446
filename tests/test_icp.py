import math
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from stages.geometry.icp import register_lidar_pair, yaw_of, yaw_seeds_from_scan_context
from stages.geometry.scancontext import scan_context

KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti00_scans"


def rigid(yaw: float, translation) -> np.ndarray:
    transform = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    transform[:2, :2] = [[c, -s], [s, c]]
    transform[:3, 3] = translation
    return transform


def apply(transform: np.ndarray, points: np.ndarray, normals: np.ndarray):
    return ((points @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32),
            (normals @ transform[:3, :3].T).astype(np.float32))


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of inv(truth) @ estimate."""
    delta = np.linalg.inv(truth) @ estimate
    angle = math.degrees(math.acos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(delta[:3, 3])), angle


def downsample(points: np.ndarray, voxel: float = 1.0):
    """What ingest hands over: voxel grid + normals from local planes (float32 arrays)."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=20))
    return np.asarray(cloud.points, np.float32), np.asarray(cloud.normals, np.float32)


def kitti_scan(index: int):
    path = KITTI / f"{index:06d}.bin"
    if not path.exists():
        pytest.skip(f"real KITTI scans not present at {KITTI}")
    return downsample(np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3])


def kitti_lidar_poses() -> list[np.ndarray]:
    values = (KITTI / "calib.txt").read_text().split()
    velo_to_cam = np.eye(4)
    velo_to_cam[:3] = np.array(values[values.index("Tr:") + 1:][:12], float).reshape(3, 4)
    poses = []
    for line in (KITTI / "poses_00_first6.txt").read_text().splitlines():
        camera = np.eye(4)
        camera[:3] = np.array(line.split(), float).reshape(3, 4)
        poses.append(np.linalg.inv(velo_to_cam) @ camera @ velo_to_cam)
    return poses


def register(src, dst, **kwargs) -> dict:
    seeds = yaw_seeds_from_scan_context(scan_context(src[0]), scan_context(dst[0]))
    return register_lidar_pair(src[0], src[1], dst[0], dst[1], seeds, **kwargs)


def test_kitti_scan_turned_around_and_shifted_is_recovered():
    src = kitti_scan(0)
    truth = rigid(math.pi, [1.5, -0.8, 0.05])  # maps SRC into DST, as the result must
    dst = apply(truth, *src)
    result = register(src, dst)
    assert result["ok"], result["reason"]
    translation, rotation = pose_error(result["transform"], truth)
    assert translation < 0.1 and rotation < 2.0
    assert result["fitness"] > 0.95 and result["rmse"] < 0.1
    assert abs(math.remainder(result["yaw"] - math.pi, 2 * math.pi)) < math.radians(2.0)


def test_kitti_turned_by_an_odd_angle_needs_no_identity_seed():
    src = kitti_scan(0)
    truth = rigid(math.radians(-117.0), [-1.0, 1.2, 0.0])
    dst = apply(truth, *src)
    result = register(src, dst)
    translation, rotation = pose_error(result["transform"], truth)
    assert result["ok"] and translation < 0.1 and rotation < 2.0


def test_kitti_frames_0_and_3_agree_with_ground_truth():
    scans = {i: kitti_scan(i) for i in (0, 1, 2, 3)}
    poses = kitti_lidar_poses()
    truth = np.linalg.inv(poses[0]) @ poses[3]  # maps frame 3 points into frame 0
    direct = register(scans[3], scans[0])
    assert direct["ok"], direct["reason"]
    assert direct["fitness"] > 0.8
    translation, rotation = pose_error(direct["transform"], truth)
    # Measured 0.47 m / 0.8 deg. Every ICP variant (voxel 0.3-1 m, point-to-point or -plane, ground
    # removed, started AT the ground truth) lands on the same 2.13 m forward motion where the given poses
    # say 2.58 m: the gap is between these scans and poses_00_first6.txt, not a registration error.
    assert translation < 0.6 and rotation < 1.5
    assert direct["transform"][0, 3] == pytest.approx(truth[0, 3], abs=0.6)
    # Registration itself is self-consistent: 3->0 directly equals the chain 3->2->1->0.
    chain = np.eye(4)
    for i in (0, 1, 2):
        step = register(scans[i + 1], scans[i])
        assert step["ok"], step["reason"]
        chain = chain @ step["transform"]
    translation, rotation = pose_error(direct["transform"], chain)
    assert translation < 0.15 and rotation < 0.5


def room_outline(step: float = 0.2, phase: float = 0.0):
    """Points along the walls of an L-shaped room with a pillar (no symmetry), in-plane wall normals."""
    corners = np.array([[-6, -3], [8, -3], [8, 2], [2, 2], [2, 7], [-6, 7]], float)
    pillar = np.array([[-3, 0], [-2, 0], [-2, 1.5], [-3, 1.5]], float)
    points, normals = [], []
    for polygon in (corners, pillar):
        for a, b in zip(polygon, np.roll(polygon, -1, axis=0)):
            length = np.linalg.norm(b - a)
            t = np.arange(phase * step, length, step) / length
            points.append(a + t[:, None] * (b - a))
            direction = (b - a) / length
            normals.append(np.tile([-direction[1], direction[0]], (len(t), 1)))
    points, normals = np.vstack(points), np.vstack(normals)
    zeros = np.zeros((len(points), 1))
    return np.hstack([points, zeros]).astype(np.float32), np.hstack([normals, zeros]).astype(np.float32)


@pytest.mark.parametrize("variant", ["exact", "z jitter", "open3d normals"])
def test_flat_2d_scan_turned_around_is_solved_in_the_plane(variant):
    src = room_outline(phase=0.0)
    truth = rigid(math.pi, [0.7, -0.4, 0.0])
    dst = apply(truth, *room_outline(phase=0.5))  # other sampling of the same walls
    if variant == "z jitter":  # float noise from a conversion: a 6-DoF solve would invent z (0.3 m seen)
        rng = np.random.default_rng(0)
        src[0][:, 2] += rng.normal(0, 1e-5, len(src[0])).astype(np.float32)
        dst[0][:, 2] += rng.normal(0, 1e-5, len(dst[0])).astype(np.float32)
    if variant == "open3d normals":  # what a naive ingest gives for z = 0 data: mostly +-z normals
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst[0].astype(np.float64)))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(8))
        dst = (dst[0], np.asarray(cloud.normals, np.float32))
        assert np.abs(dst[1][:, 2]).mean() > 0.5
    result = register(src, dst, max_correspondence=0.5)
    assert result["ok"], result["reason"]
    translation, rotation = pose_error(result["transform"], truth)
    assert translation < 0.05 and rotation < 1.0
    transform = result["transform"]
    # no spurious z, roll or pitch: a pure planar motion
    assert transform[2, 3] == pytest.approx(0.0, abs=1e-4) and transform[2, 2] == 1.0
    assert np.all(transform[2, :2] == 0.0) and np.all(transform[:2, 2] == 0.0)
    assert result["fitness"] > 0.95


def test_flat_scans_at_another_height_keep_the_height_offset():
    src = room_outline()
    truth = rigid(math.radians(40.0), [0.3, 0.2, 0.0])
    points, normals = apply(truth, *room_outline())
    dst = (points + np.float32([0, 0, 0.25]), normals)
    result = register(src, dst, max_correspondence=0.5)
    assert result["ok"] and result["transform"][2, 3] == pytest.approx(0.25)
    assert pose_error(result["transform"], truth)[1] < 1.0


@pytest.mark.parametrize("count", [0, 5])
def test_too_few_points_is_a_rejection_not_an_exception(count):
    rng = np.random.default_rng(0)
    tiny = rng.normal(size=(count, 3)).astype(np.float32)
    normals = np.tile(np.float32([0, 0, 1]), (count, 1))
    src = room_outline()
    for a, b in (((tiny, normals), src), (src, (tiny, normals))):
        result = register_lidar_pair(a[0], a[1], b[0], b[1], [0.0])
        assert result["ok"] is False and "too few points" in result["reason"]
        assert result["fitness"] == 0.0 and np.array_equal(result["transform"], np.eye(4))


def test_non_finite_points_are_dropped_and_bad_shapes_rejected():
    src = room_outline()
    points, normals = src[0].copy(), src[1].copy()
    points[::3] = np.nan
    result = register_lidar_pair(points, normals, src[0], src[1], [0.0], max_correspondence=0.5)
    assert result["ok"] and pose_error(result["transform"], np.eye(4))[0] < 0.05
    result = register_lidar_pair(src[0][:, :2], src[1], src[0], src[1], [0.0])
    assert result["ok"] is False and result["reason"].startswith("malformed input")
    result = register_lidar_pair(src[0], src[1][:10], src[0], src[1], [0.0])
    assert result["ok"] is False and result["reason"].startswith("malformed input")


def test_clouds_far_apart_have_no_correspondences():
    src = room_outline()
    dst = apply(rigid(0.0, [500.0, 0.0, 0.0]), *src)
    result = register_lidar_pair(src[0], src[1], dst[0], dst[1], [0.0, math.pi])
    assert result["ok"] is False and result["reason"] == "no correspondences within max_correspondence"


def test_seeds_hold_the_best_shift_its_opposite_and_extras():
    src = room_outline()
    truth_yaw = math.radians(90.0)
    dst = apply(rigid(truth_yaw, [0, 0, 0]), *src)
    for extra in (0, 1, 3):
        seeds = yaw_seeds_from_scan_context(scan_context(src[0]), scan_context(dst[0]), extra=extra)
        assert len(seeds) == 2 + extra
        assert all(-math.pi < s <= math.pi for s in seeds)
        assert abs(math.remainder(seeds[0] - truth_yaw, 2 * math.pi)) <= math.radians(3.0)
        assert abs(math.remainder(seeds[1] - seeds[0] - math.pi, 2 * math.pi)) < 1e-9


def test_yaw_of_reads_the_heading():
    assert yaw_of(rigid(2.5, [1, 2, 3])) == pytest.approx(2.5)
    assert yaw_of(rigid(-3.0, [0, 0, 0])) == pytest.approx(-3.0)


def test_running_out_of_iterations_is_reported(monkeypatch):
    import stages.geometry.icp as icp

    monkeypatch.setattr(icp, "COARSE_STAGES", ((8.0, 1),))  # leave most of the work to the fine pass
    src = room_outline()
    dst = apply(rigid(math.radians(20.0), [1.0, 0.5, 0.0]), *src)
    cut_short = register_lidar_pair(src[0], src[1], dst[0], dst[1], [0.0], iterations=1, max_correspondence=0.5)
    assert cut_short["ok"] is False and cut_short["reason"] == "did not converge"
    assert np.array_equal(cut_short["transform"], np.eye(4))
    enough = register_lidar_pair(src[0], src[1], dst[0], dst[1], [0.0], iterations=30, max_correspondence=0.5)
    assert enough["ok"], enough["reason"]


def test_a_mirror_image_is_no_rigid_motion_of_the_scan():
    """calibrate's empirical null (verify.null = mirror): a KITTI scan checked against the next scan scores
    high; against that scan's mirror image (y -> -y), which keeps the street but no rigid motion makes it,
    it scores well below. Mirroring touches only the second frame of each pair."""
    from schemas.config import VerifyConfig
    from stages.geometry.paircheck import check_params, check_shard

    scans = [kitti_scan(i) for i in (0, 1)]
    frames = {i: (xyz, normals, scan_context(xyz)) for i, (xyz, normals) in enumerate(scans)}

    def score(mirror: bool) -> float:
        task = {"modality": "lidar", "pairs": np.array([[0, 1]]), "frames": frames, "mirror": mirror,
                "params": check_params(VerifyConfig().model_dump()), "image_size": None, "vertical_fov": None}
        row = check_shard(task).to_pylist()[0]
        return row["score"] if row["ok"] else 0.0

    as_is, mirrored = score(False), score(True)
    assert as_is > 0.9, as_is
    assert mirrored < as_is - 0.15, (as_is, mirrored)
