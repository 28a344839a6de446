"""3D LiDAR local submaps (verify.lidar_submap_radius): built from chained 4x4 temporal registrations, used
as the target of a pair's check."""
import numpy as np

from schemas.config import VerifyConfig
from stages.geometry.paircheck import check_params, check_shard
from stages.geometry.scancontext import scan_context
from stages.geometry.submaps import build_lidar_submap, submap_members
from tests.test_icp import apply, kitti_lidar_poses, kitti_scan, pose_error, rigid


def test_the_chain_of_4x4_links_stops_at_a_failed_link_and_at_the_radius():
    links = np.stack([rigid(0.05, [1.0, 0.0, 0.1])] * 9)
    ok = np.ones(9, bool)
    ok[6] = False
    members = dict(submap_members(4, links, ok, radius=10.0, max_frames=10))
    assert sorted(members) == [0, 1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose(members[6], links[4] @ links[5])
    np.testing.assert_allclose(members[3], np.linalg.inv(links[3]), atol=1e-12)
    assert sorted(dict(submap_members(4, links, ok, radius=2.5, max_frames=10))) == [2, 3, 4, 5, 6]
    assert sorted(dict(submap_members(4, links, ok, radius=10.0, max_frames=1))) == [3, 4, 5]


def test_a_neighbours_points_land_in_the_frames_coordinates():
    """Frame 1 stands 2 m ahead of frame 0: its view of a wall 5 m ahead of frame 1 (3 m ahead of it) lands
    7 m ahead of frame 0 in frame 0's submap, beside frame 0's own wall."""
    y, z = np.meshgrid(np.linspace(-3, 3, 13), np.linspace(0, 2, 5))
    wall = lambda x: np.stack([np.full(y.size, x), y.ravel(), z.ravel()], axis=1)  # noqa: E731
    frames = {0: wall(4.0), 1: wall(5.0)}
    links = rigid(0.0, [2.0, 0.0, 0.0])[None]  # link 0 maps frame 1's points into frame 0
    xyz, normals, members = build_lidar_submap(0, frames.__getitem__, links, np.ones(1, bool), radius=5.0,
                                               max_frames=3, voxel=0.25, normal_radius=1.0, normal_max_nn=20)
    assert members == [0, 1]
    assert sorted(np.unique(np.round(xyz[:, 0], 3)).tolist()) == [4.0, 7.0]
    assert np.allclose(np.abs(normals[:, 0]), 1.0, atol=1e-3)  # the walls' normals, not noise


def test_a_scan_registered_against_the_earlier_frames_submap():
    """Real KITTI scans 0-5: frame 5 against frame 0's submap (frames 0-2 chained with their true relative
    poses) overlaps more than against scan 0 alone, at a pose as close to the true one; a pair closer in time than
    the submap's span keeps the scan target (the submap would hold the frame itself)."""
    scans = [kitti_scan(i) for i in range(6)]
    poses = kitti_lidar_poses()
    links = np.stack([np.linalg.inv(poses[k]) @ poses[k + 1] for k in range(5)])
    sub_xyz, sub_normals, members = build_lidar_submap(
        0, lambda j: scans[j][0], links, np.ones(5, bool), radius=3.0, max_frames=2, voxel=1.0, normal_radius=2.5,
        normal_max_nn=20)
    assert members == [0, 1, 2]
    frames = {i: (xyz, normals, scan_context(xyz)) for i, (xyz, normals) in enumerate(scans)}
    params = check_params(VerifyConfig().model_dump())

    def check(pair, targets, span=2) -> dict:
        task = {"modality": "lidar", "pairs": np.array([pair]), "frames": frames, "mirror": False, "params": params,
                "targets": targets, "submap_span": span, "image_size": None, "vertical_fov": None}
        return check_shard(task).to_pylist()[0]

    alone, against_submap = check((0, 5), {}), check((0, 5), {0: (sub_xyz, sub_normals)})
    assert alone["ok"] and against_submap["ok"]
    assert against_submap["score"] > alone["score"] + 0.03, (alone["score"], against_submap["score"])
    truth = np.linalg.inv(poses[0]) @ poses[5]
    moved, turned = pose_error(np.array(against_submap["relative_pose"]).reshape(4, 4), truth)
    moved_alone, turned_alone = pose_error(np.array(alone["relative_pose"]).reshape(4, 4), truth)
    # the given poses and these scans disagree by ~0.5 m over a few frames (tests/test_icp.py): as close as
    # scan against scan gets, or closer (measured 0.56 m / 0.5 deg against 0.74 m / 0.6 deg)
    assert moved < 0.6 and turned < 1.5 and moved <= moved_alone + 0.05, (moved, turned, moved_alone, turned_alone)
    # verify confirms a pair that passes (frames 0 and 3, 2.6 m apart) the other way round, scan 0 against
    # frame 3's submap: here one that holds only frame 3 itself, then one of another street (40 m off)
    own = {0: (sub_xyz, sub_normals), 3: scans[3]}
    elsewhere = {0: (sub_xyz, sub_normals), 3: (scans[3][0] + np.float32([40.0, 0.0, 0.0]), scans[3][1])}

    def confirmed(targets) -> dict:
        task = {"modality": "lidar", "pairs": np.array([(0, 3)]), "frames": frames, "mirror": False,
                "params": params, "targets": targets, "submap_span": 2, "confirm_above": 0.5,
                "image_size": None, "vertical_fov": None}
        return check_shard(task).to_pylist()[0]

    one_way, both_ways = check((0, 3), own), confirmed(own)
    assert one_way["ok"] and both_ways["ok"] and 0.5 <= both_ways["score"] <= one_way["score"]
    assert both_ways["relative_pose"] == one_way["relative_pose"]  # the pose stays the first direction's
    refuted = confirmed(elsewhere)
    assert refuted["score"] < 0.5 and refuted["reason"].startswith("the other direction scored"), refuted
    near = check((0, 2), {0: (sub_xyz, sub_normals)})
    assert near["score"] == check((0, 2), {})["score"]  # frame 2 is in 0's submap: scan against scan
    # the submap is in frame 0's coordinates: frame 1's cloud moved by its link lies on it
    moved_xyz, _ = apply(links[0], *scans[1])
    gap = np.linalg.norm(moved_xyz[:200, None, :] - sub_xyz[None, :, :], axis=2).min(axis=1)
    assert np.median(gap) < 0.5


def test_two_point_ransac_finds_the_motion_among_outliers():
    from stages.geometry.bev_seed import ransac_rigid_2d

    rng = np.random.default_rng(0)
    src = rng.uniform(-30, 30, (60, 2))
    yaw, shift = 2.5, np.array([3.0, -1.5])
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    dst = src @ rotation.T + shift
    dst[:40] = rng.uniform(-30, 30, (40, 2))  # two thirds of the matches are wrong
    transform, inliers = ransac_rigid_2d(src, dst, threshold=0.5)
    assert inliers == 20
    np.testing.assert_allclose(transform[:2, :2], rotation, atol=1e-9)
    np.testing.assert_allclose(transform[:2, 2], shift, atol=1e-9)
    single, none = ransac_rigid_2d(src[:1], dst[:1], 0.5)  # one match fixes no motion
    assert none == 0 and np.array_equal(single, np.eye(3))


def test_the_density_image_seed_recovers_a_turned_and_shifted_kitti_scan():
    """MapClosures-style seed (bev_seed): a real scan against itself turned by 150 degrees and moved 4 m
    sideways; the seed gives heading and translation, which Scan Context seeds do not."""
    from stages.geometry.bev_seed import bev_orb_seed

    xyz, _ = kitti_scan(0)
    truth = rigid(np.radians(150.0), [1.0, 4.0, 0.0])  # maps the moved cloud back onto scan 0
    moved = (xyz - truth[:3, 3]) @ truth[:3, :3]  # scan 0 seen from the moved sensor
    seed, inliers = bev_orb_seed(moved, xyz, resolution=0.5)
    assert inliers >= 10, inliers
    moved_by, turned_by = pose_error(seed, truth)
    assert moved_by < 1.0 and turned_by < 3.0, (moved_by, turned_by)


def test_a_lidar_pair_registered_at_the_place_radius_is_not_accepted():
    """verify.max_translation sits inside evaluate.radius: registrations are good to a few centimetres, so a
    pair registered within a few centimetres of the radius may well lie beyond it."""
    from schemas.config import EvaluateConfig
    from stages.geometry.paircheck import _passes

    cfg = VerifyConfig().model_dump()
    assert cfg["max_translation"] < EvaluateConfig().radius
    params = check_params(cfg)
    for metres, accepted in ((2.85, True), (2.95, False), (3.0, False)):
        res = {"ok": True, "fitness": 0.9, "rmse": 0.1, "transform": rigid(0.3, [0.0, metres, 0.0])}
        assert _passes(res, 0.8, params) is accepted, metres
