"""2D laser verification: settings from the data, submaps, the correlative matcher, nulls, and the stages on a
synthetic CARMEN log (ray-cast 180-degree scans of a small building, driven round twice, once each way)."""
from __future__ import annotations

import gzip
import json
import logging
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from stages.geometry import correlative as co
from stages.geometry.paircheck2d import (LINK_MAX_STEP_RATIO, LINK_REPAIR_MIN_MARGIN, NULL_NEAR_WINDOW, NULL_SEED,
                                         apply_step_prior, bridge_links, failure_warning, far_apart, mark_weak_links,
                                         null_pairs, null_threshold, planar_schema, predict_links,
                                         refine_links_against_submaps, repair_links, settle_links)
from stages.geometry.sensor_settings import derive_settings, measure_scans
from stages.geometry.submaps import build_submap, se2, se2_inv, submap_members, transform_xy, voxelise_xy

CARMEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"


def building() -> np.ndarray:
    """Wall segments (S, 4) of a 20 x 12 m building: outer walls, an inner block, asymmetric clutter."""
    walls = [(0, 0, 20, 0), (20, 0, 20, 12), (20, 12, 0, 12), (0, 12, 0, 0),
             (4, 4, 16, 4), (16, 4, 16, 8), (16, 8, 4, 8), (4, 8, 4, 4),
             (2.0, 0, 2.0, 1.2), (9, 12, 9, 10.8), (18.5, 5, 20, 5), (11, 0, 12, 1), (0, 9, 1.5, 10),
             (6, 10.5, 7, 10.5), (13, 1.5, 13.8, 1.5), (18, 10, 19, 11), (1, 6, 1.6, 6.6)]
    rng = np.random.default_rng(11)  # doors and cabinets along the corridor walls: no two stretches alike
    for _ in range(40):
        side = rng.integers(4)
        u, length = rng.uniform(1, 19), rng.uniform(0.3, 0.9)
        depth = rng.uniform(0.2, 0.6)
        if side == 0:
            walls.append((u, depth, u + length, depth + rng.uniform(-0.3, 0.3)))
        elif side == 1:
            walls.append((u, 12 - depth, u + length, 12 - depth))
        elif side == 2:
            v = rng.uniform(1, 11)
            walls.append((depth, v, depth + rng.uniform(-0.2, 0.2), v + length))
        else:
            v = rng.uniform(1, 11)
            walls.append((20 - depth, v, 20 - depth, v + length))
    return np.asarray(walls, dtype=np.float64)


def ray_cast(x: float, y: float, yaw: float, walls: np.ndarray, beams: int = 181, max_range: float = 30.0):
    angles = yaw + np.linspace(-math.pi / 2, math.pi / 2, beams)
    d = np.stack([np.cos(angles), np.sin(angles)], 1)
    a, e = walls[:, :2], walls[:, 2:] - walls[:, :2]
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    diff = a[None] - np.array([x, y])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (diff[..., 0] * e[None, :, 1] - diff[..., 1] * e[None, :, 0]) / denom
        u = (diff[..., 0] * d[:, None, 1] - diff[..., 1] * d[:, None, 0]) / denom
    t = np.where((t > 0) & (u >= 0) & (u <= 1) & np.isfinite(t), t, np.inf).min(axis=1)
    return np.where(t < max_range, t, 0.0)


def loop_poses() -> np.ndarray:
    """(N, 3) x, y, yaw: round the corridor ring anticlockwise, then clockwise, ~1 m steps."""
    corners = [(2, 2), (18, 2), (18, 10), (2, 10), (2, 2)]
    pts = []
    for (x0, y0), (x1, y1) in zip(corners[:-1], corners[1:]):
        steps = int(round(math.hypot(x1 - x0, y1 - y0)))
        for s in range(steps):
            pts.append((x0 + (x1 - x0) * s / steps, y0 + (y1 - y0) * s / steps, math.atan2(y1 - y0, x1 - x0)))
    forward = np.asarray(pts)
    backward = forward[::-1].copy()
    backward[:, 2] = np.arctan2(-np.sin(backward[:, 2]), -np.cos(backward[:, 2]))
    return np.concatenate([forward, backward[1:]])


def scan_points(ranges: np.ndarray) -> np.ndarray:
    angles = np.linspace(-math.pi / 2, math.pi / 2, len(ranges))
    keep = ranges > 0
    return np.stack([ranges[keep] * np.cos(angles[keep]), ranges[keep] * np.sin(angles[keep]),
                     np.zeros(keep.sum())], 1)


@pytest.fixture(scope="module")
def world():
    walls = building()
    poses = loop_poses()
    rng = np.random.default_rng(3)
    scans = [ray_cast(x, y, t, walls) + rng.normal(0, 0.01, 181) * 1.0 for x, y, t in poses]
    return walls, poses, [np.where(s > 0.05, s, 0.0) for s in scans]


def test_settings_from_the_data(world):
    _, _, scans = world
    points = [scan_points(s) for s in scans]
    measured = measure_scans(points)
    assert measured["planar"] and measured["points_per_scan"] > 150
    derived = derive_settings(measured, points)
    assert derived["voxel"] == pytest.approx(np.clip(0.01 * measured["p95_range"], 0.03, 1.5), abs=1e-4)
    assert derived["normal_radius"] == pytest.approx(4 * derived["voxel"], abs=1e-3)
    assert 10 <= derived["min_points"] <= 50 and derived["min_points"] < derived["points_after_voxel"]
    assert derive_settings(measured, points, voxel=0.5)["voxel"] == 0.5  # a user's voxel wins
    cloud3d = np.random.default_rng(0).normal(size=(500, 3)) * [20, 20, 2]
    three_d = measure_scans([cloud3d])
    assert not three_d["planar"] and "grid_resolution" not in derive_settings(three_d)


def test_submap_chain_stops_at_a_failed_link_and_at_the_radius():
    links = np.stack([se2(1.0, 0.0, 0.1)] * 9)
    ok = np.ones(9, bool)
    ok[6] = False  # frames 6 and 7 are not linked
    members = dict(submap_members(4, links, ok, radius=10.0, max_frames=10))
    assert sorted(members) == [0, 1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose(members[6], links[4] @ links[5])
    np.testing.assert_allclose(members[3], se2_inv(links[3]))
    assert sorted(dict(submap_members(4, links, ok, radius=2.5, max_frames=10))) == [2, 3, 4, 5, 6]
    scans = [np.array([[1.0, 0.0], [1.0, 0.05]])] * 10
    pts, frames = build_submap(0, scans, links, ok, radius=1.5, max_frames=3, voxel=0.5)
    assert frames == [0, 1] and len(pts) == 2  # the two frames' points fall into two voxels
    np.testing.assert_allclose(voxelise_xy(np.array([[0.1, 0.1], [0.2, 0.2], [5.0, 5.0]]), 1.0),
                               [[0.15, 0.15], [5.0, 5.0]])


def _params(scans) -> co.MatchParams:
    points = [scan_points(s) for s in scans]
    return co.params_from_settings(derive_settings(measure_scans(points), points))


@pytest.mark.parametrize("dx, dy, dyaw", [(0.9, -0.6, 2.6), (-1.8, 0.4, -1.2), (0.0, 0.0, math.pi)])
def test_correlative_match_recovers_a_pose_from_any_heading(world, dx, dy, dyaw):
    walls, _, scans = world
    p = _params(scans)
    x, y, yaw = 9.0, 2.0, 0.3
    ref = ray_cast(x, y, yaw, walls)
    ref_pts = np.concatenate([transform_xy(se2(0, 0, k * math.pi / 2),
                                           scan_points(ray_cast(x, y, yaw + k * math.pi / 2, walls))[:, :2])
                              for k in range(4)])  # four scans turned on the spot: a 360-degree "submap"
    fld = co.likelihood_field(ref_pts, p)
    qx, qy, qyaw = x + dx, y + dy, yaw + dyaw
    query = co.prepare_query(scan_points(ray_cast(qx, qy, qyaw, walls))[:, :2], p)
    res = co.match(query, fld, p)
    truth = se2_inv(se2(x, y, yaw)) @ se2(qx, qy, qyaw)  # query frame into the map's frame
    err = se2_inv(truth) @ res["pose"]
    assert res["ok"] and res["likelihood"] > 0.8 and res["score"] > 0.9
    assert math.hypot(*err[:2, 2]) < 0.15 and abs(math.atan2(err[1, 0], err[0, 0])) < math.radians(2)
    assert len(ref) == 181
    mirror = co.match(co.prepare_query(co.mirrored(query.points), p), fld, p)
    assert mirror["likelihood"] < res["likelihood"] - 0.1  # the clutter is not mirror-symmetric


def test_a_corridor_fits_at_other_poses_a_cluttered_place_at_one(world):
    """second_likelihood: the best search result farther than mode_distance / mode_angle_deg from the found
    pose. Bare parallel walls fit a scan slid along them about as well as at the true pose (small margin);
    the building's clutter fits at one pose only."""
    walls, _, scans = world
    p = _params(scans)
    assert p.mode_distance == pytest.approx(co.MODE_SIGMAS * p.sigma)
    x, y, yaw = 9.0, 2.0, 0.3
    ref = np.concatenate([transform_xy(se2(0, 0, k * math.pi / 2),
                                       scan_points(ray_cast(x, y, yaw + k * math.pi / 2, walls))[:, :2])
                          for k in range(4)])
    place = co.match(co.prepare_query(scan_points(ray_cast(x + 0.5, y, yaw, walls))[:, :2], p),
                     co.likelihood_field(ref, p), p)
    corridor_walls = np.array([(-30.0, -1.2, 30.0, -1.2), (-30.0, 1.2, 30.0, 1.2)])
    corridor = np.concatenate([transform_xy(se2(0, 0, k * math.pi), scan_points(ray_cast(0, 0, k * math.pi,
                                                                                         corridor_walls))[:, :2])
                               for k in range(2)])
    slid = co.match(co.prepare_query(scan_points(ray_cast(0.5, 0.2, 0.0, corridor_walls))[:, :2], p),
                    co.likelihood_field(corridor, p), p)
    assert place["ok"] and slid["ok"] and slid["likelihood"] > 0.8
    place_margin, corridor_margin = (r["likelihood"] - r["second_likelihood"] for r in (place, slid))
    assert corridor_margin < 0.05 and place_margin > corridor_margin + 0.1, (place_margin, corridor_margin)


def _links_table(rel: np.ndarray, ok: np.ndarray, margin: np.ndarray | None = None) -> pa.Table:
    """A consecutive-scan link table (planar_schema) with the given SE(2) poses and ok flags."""
    n = len(rel)
    lifted = np.tile(np.eye(4), (n, 1, 1))
    lifted[:, :2, :2], lifted[:, :2, 3] = rel[:, :2, :2], rel[:, :2, 2]
    columns = {"src": np.arange(n), "dst": np.arange(1, n + 1), "ok": ok, "reason": ["" if o else "weak" for o in ok],
               "score": np.where(ok, 0.8, 0.3), "inliers": np.zeros(n, int), "rmse": np.full(n, np.nan),
               "yaw": np.arctan2(rel[:, 1, 0], rel[:, 0, 0]), "relative_pose": list(lifted.reshape(n, 16)),
               "likelihood": np.where(ok, 0.8, 0.3), "margin": np.zeros(n) if margin is None else margin}
    schema = planar_schema()
    return pa.table({name: pa.array(columns[name], schema.field(name).type) for name in schema.names}, schema=schema)


def _with_reasons(table: pa.Table, reasons: dict[int, str]) -> pa.Table:
    """The link table with the reasons of some rows ({row: reason}) replaced."""
    column = table.column("reason").to_pylist()
    for row, reason in reasons.items():
        column[row] = reason
    return table.set_column(table.schema.get_field_index("reason"), "reason", pa.array(column, pa.string()))


def _true_links(poses: np.ndarray, frames: int) -> np.ndarray:
    """(frames - 1, 3, 3) the steps between the first frames of the (N, 3) x, y, yaw poses."""
    return np.stack([se2_inv(se2(*poses[k])) @ se2(*poses[k + 1]) for k in range(frames - 1)])


def _planar_store(ranges: list) -> SimpleNamespace:
    """What the link functions read of a PlanarStore: the frame count, each scan's points, the matcher."""
    return SimpleNamespace(frames=len(ranges), scan=lambda i: scan_points(ranges[i])[:, :2], params=_params(ranges),
                           meta={"sensor_settings": {"voxel": 0.1}})


def test_weak_and_ambiguous_links_fail():
    table = _links_table(np.stack([np.eye(3)] * 4), np.ones(4, bool), np.array([0.3, 0.05, 0.2, 0.05]))
    table = table.set_column(table.schema.get_field_index("score"), "score",
                             pa.array([0.40, 0.55, 0.55, 0.70], pa.float32()))
    marked = mark_weak_links(table)
    assert marked.column("ok").to_pylist() == [False, False, True, True]  # weak; fits little, at two poses alike
    reasons = marked.column("reason").to_pylist()
    assert reasons[0].startswith("weak registration (score 0.40") and "ambiguous" in reasons[1]


def test_a_failed_link_is_repaired_against_a_submap(world):
    _, poses, scans = world
    scans = scans[:24]
    store = _planar_store(scans)
    truth = _true_links(poses, len(scans))
    ok = np.ones(len(truth), bool)
    ok[10] = False  # failed: the identity in its place
    rel = truth.copy()
    rel[10] = np.eye(3)
    repaired, count = repair_links(store, _links_table(rel, ok))
    assert count == 1 and repaired.column("ok").to_pylist() == [True] * len(truth)
    row = repaired.slice(10, 1).to_pylist()[0]
    assert row["reason"].startswith("repaired against a submap") and row["margin"] >= LINK_REPAIR_MIN_MARGIN
    pose = np.asarray(row["relative_pose"]).reshape(4, 4)
    assert np.hypot(*(pose[:2, 3] - truth[10][:2, 2])) < 0.1
    assert abs(math.remainder(row["yaw"] - math.atan2(truth[10][1, 0], truth[10][0, 0]), 2 * math.pi)) < math.radians(2)
    before = _links_table(rel, ok)
    for name in ("ok", "reason", "score", "relative_pose"):  # the links that held are untouched
        assert repaired.column(name).to_pylist()[:10] == before.column(name).to_pylist()[:10]
    # with every link failed there is no submap to register against: nothing changes
    none_ok = np.zeros(len(truth), bool)
    unchanged, count = repair_links(store, _links_table(rel, none_ok))
    assert count == 0 and not any(unchanged.column("ok").to_pylist())


def test_a_link_too_long_for_the_robot_fails_and_is_repaired(world):
    _, poses, scans = world
    scans = scans[:30]
    store = _planar_store(scans)
    truth = _true_links(poses, len(scans))
    rel = truth.copy()
    rel[12] = se2(4.0, 0.5, 0.0)  # a corridor slid by 3 m: fits, and even looks confident
    settled, summary = settle_links(store, _links_table(rel, np.ones(len(rel), bool), np.full(len(rel), 0.3)),
                                    repair=True, step_prior=1.0)
    typical = np.median(np.hypot(truth[:, 0, 2], truth[:, 1, 2]))
    assert summary["link_max_step"] == pytest.approx(LINK_MAX_STEP_RATIO * typical, rel=0.05)
    row = settled.slice(12, 1).to_pylist()[0]
    assert row["ok"] and row["reason"].startswith("repaired against a submap")
    assert np.hypot(*(np.asarray(row["relative_pose"]).reshape(4, 4)[:2, 3] - truth[12][:2, 2])) < 0.1
    unrepaired, _ = settle_links(store, _links_table(rel, np.ones(len(rel), bool), np.full(len(rel), 0.3)),
                                 repair=False, step_prior=0.0)
    row = unrepaired.slice(12, 1).to_pylist()[0]
    assert not row["ok"] and row["reason"].startswith("implausible step")
    assert sum(unrepaired.column("ok").to_pylist()) == len(rel) - 1


def test_the_step_prior_decides_along_a_corridor_and_nowhere_else(world):
    corridor = np.array([(-60.0, -1.5, 60.0, -1.5), (-60.0, 1.5, 60.0, 1.5)])  # no end within range
    # noiseless and within 8 m (sparser far points take their normals from both walls): the walls fix y and yaw only
    ranges = [ray_cast(float(x), 0.0, 0.0, corridor, max_range=8.0) for x in range(26)]
    store = _planar_store(ranges)
    rel = np.stack([se2(1.0, 0.0, 0.0)] * 25)
    rel[20:] = np.eye(3)  # what the search finds in a corridor: no motion fits as well as the true step
    margin = np.where(np.arange(25) < 20, 0.3, 0.01)  # the first 20 are confident: the typical step is 1 m
    refined, summary = apply_step_prior(store, _links_table(rel, np.ones(25, bool), margin), weight=1.0)
    poses = np.array(refined.column("relative_pose").to_pylist()).reshape(-1, 4, 4)
    np.testing.assert_allclose(poses[20:, 0, 3], 1.0, atol=0.05)
    np.testing.assert_allclose(poses[20:, 1, 3], 0.0, atol=0.05)
    assert summary["link_step_prior"] == pytest.approx([1.0, 0.0]) and summary["links_moved_by_step_prior"] == 5
    off, _ = apply_step_prior(store, _links_table(rel, np.ones(25, bool), margin), weight=0.0)
    assert off.column("relative_pose").to_pylist() == _links_table(rel, np.ones(25, bool)).column("relative_pose").to_pylist()
    # the step limit holds for the refinement too: a link it would carry beyond max_step keeps its searched pose
    capped, summary = apply_step_prior(store, _links_table(rel, np.ones(25, bool), margin), weight=1.0, max_step=0.5)
    poses = np.array(capped.column("relative_pose").to_pylist()).reshape(-1, 4, 4)
    np.testing.assert_allclose(poses[20:, :2, 3], 0.0, atol=1e-9)
    assert summary["links_kept_against_step_prior"] == 25
    # where the walls fix the pose the prior moves nothing: the building's true links stay where they are
    _, poses_w, scans = world
    scans = scans[:25]
    building_store = _planar_store(scans)
    truth = np.stack([se2_inv(se2(*poses_w[k])) @ se2(*poses_w[k + 1]) for k in range(24)])
    kept, _ = apply_step_prior(building_store, _links_table(truth, np.ones(24, bool), np.full(24, 0.3)), weight=1.0)
    kept_poses = np.array(kept.column("relative_pose").to_pylist()).reshape(-1, 4, 4)
    assert np.hypot(kept_poses[:, 0, 3] - truth[:, 0, 2], kept_poses[:, 1, 3] - truth[:, 1, 2]).max() < 0.05


def test_a_link_that_slid_along_a_corridor_is_predicted_from_its_neighbours():
    corridor = np.array([(-60.0, -1.5, 60.0, -1.5), (-60.0, 1.5, 60.0, 1.5)])  # no end within range
    ranges = [ray_cast(float(x), 0.0, 0.0, corridor, max_range=8.0) for x in range(26)]
    store = _planar_store(ranges)
    rel = np.stack([se2(1.0, 0.0, 0.0)] * 25)
    ok = np.ones(25, bool)
    rel[12], ok[12] = se2(2.6, 0.0, 0.0), False  # the search slid 1.6 m too far and the step limit failed it
    rel[18], ok[18] = se2(0.0, 0.0, 0.0), False  # scored too little: its rotation is not trusted either
    table = _with_reasons(_links_table(rel, ok), {12: "implausible step (2.600 m > 2.000 m)",
                                                  18: "weak registration (score 0.30 < 0.45)"})
    predicted, count = predict_links(store, table, min_fit=0.85, max_step=2.0)
    assert count == 1 and predicted.column("ok").to_pylist() == [True] * 18 + [False] + [True] * 6
    row = predicted.slice(12, 1).to_pylist()[0]
    assert row["reason"].startswith("predicted from the neighbouring links")
    assert np.hypot(*(np.asarray(row["relative_pose"]).reshape(4, 4)[:2, 3] - [1.0, 0.0])) < 0.1
    for name in ("ok", "reason", "relative_pose"):  # the other links are untouched
        assert predicted.column(name).to_pylist()[:12] == table.column(name).to_pylist()[:12]
    unchanged, count = predict_links(store, table, min_fit=0.0, max_step=2.0)  # off
    assert count == 0 and unchanged.column("ok").to_pylist() == ok.tolist()
    # a scan that lies far worse on the previous one's lines at the predicted step stays failed: a doorway
    doorway = np.array([(-60.0, -1.5, 60.0, -1.5), (-60.0, 1.5, 0.6, 1.5), (0.6, 1.5, 0.6, 6.0), (1.4, 1.5, 1.4, 6.0),
                        (1.4, 1.5, 60.0, 1.5)])
    near_store = _planar_store([ray_cast(0.0, 0.0, 0.0, doorway, max_range=8.0)] * 4)  # the robot stood there
    stood = np.stack([se2(1.2, 0.0, 0.0), np.eye(3), se2(1.2, 0.0, 0.0)])  # its neighbours: a metre per link
    doubtful = _with_reasons(_links_table(stood, np.array([True, False, True])),
                             {1: "weak registration (score 0.55, margin 0.01 < 0.1: ambiguous)"})
    kept, count = predict_links(near_store, doubtful, min_fit=0.85)
    assert count == 0 and kept.column("ok").to_pylist() == [True, False, True]


def test_a_failed_link_is_predicted_from_neighbours_the_step_prior_has_refined():
    # a corridor whose last links held at no motion (what the search finds there) with one slid link among them:
    # the prediction must read the neighbours after the step prior moved them to the robot's 1 m, not before
    corridor = np.array([(-60.0, -1.5, 80.0, -1.5), (-60.0, 1.5, 80.0, 1.5)])
    store = _planar_store([ray_cast(float(x), 0.0, 0.0, corridor, max_range=8.0) for x in range(37)])
    rel = np.stack([se2(1.0, 0.0, 0.0)] * 36)
    rel[30:] = np.eye(3)
    rel[33] = se2(2.6, 0.0, 0.0)  # slid 1.6 m too far: the step limit (2 typical steps) fails it
    margin = np.where(np.arange(36) < 30, 0.3, 0.01)  # 30 confident links: the typical step is 1 m
    settled, summary = settle_links(store, _links_table(rel, np.ones(36, bool), margin), repair=False,
                                    step_prior=1.0, predict_min_fit=0.85)
    assert summary["links_predicted"] == 1 and all(settled.column("ok").to_pylist())
    assert settled.column("reason").to_pylist()[33].startswith("predicted from the neighbouring links")
    poses = np.array(settled.column("relative_pose").to_pylist()).reshape(-1, 4, 4)
    np.testing.assert_allclose(poses[30:, 0, 3], 1.0, atol=0.1)


def test_links_refined_against_the_submap_of_the_frames_before_them(world):
    _, poses, scans = world
    scans = scans[:24]
    store = _planar_store(scans)
    truth = _true_links(poses, len(scans))
    rel = truth.copy()
    for k in (5, 11, 17):  # held, but off as a scan-to-scan registration can be
        rel[k] = rel[k] @ se2(0.25, -0.15, math.radians(2.5))
    rel[8] = rel[8] @ se2(0.25, -0.15, math.radians(2.5))  # a prediction: a guess, left as it is
    table = _with_reasons(_links_table(rel, np.ones(len(rel), bool)),
                          {8: "predicted from the neighbouring links (line fit 0.90, matched 0.80)"})
    refined, count = refine_links_against_submaps(store, table, radius=10.0, max_frames=12)
    out = np.array(refined.column("relative_pose").to_pylist()).reshape(-1, 4, 4)
    error = np.stack([se2_inv(t) @ co.to_3x3(o) for t, o in zip(truth, out)])
    shift, turn = np.hypot(error[:, 0, 2], error[:, 1, 2]), np.degrees(np.abs(np.arctan2(error[:, 1, 0], error[:, 0, 0])))
    exact = np.setdiff1d(np.arange(1, len(rel)), [5, 8, 11, 17])  # link 0: frame 0's submap is its one scan
    assert (shift[[5, 11, 17]] < 0.05).all() and (turn[[5, 11, 17]] < 0.5).all()
    assert (shift[exact] < 0.05).all() and (turn[exact] < 0.5).all()
    np.testing.assert_allclose(out[[0, 8]], np.array(table.column("relative_pose").to_pylist()).reshape(-1, 4, 4)[[0, 8]])
    assert count >= 3 and refined.column("ok").to_pylist() == table.column("ok").to_pylist()
    assert np.allclose(refined.column("yaw").to_numpy(), np.arctan2(out[:, 1, 0], out[:, 0, 0]))


def test_failed_links_are_bridged_at_the_measured_neighbours_constant_velocity(tmp_path):
    from stages.geometry.link_reasons import BRIDGED_REASON, is_bridged, is_predicted
    from stages.geometry.link_reasons import STEP_BRIDGED, STEP_PREDICTED
    from stages.io.odometry import predicted_steps

    rel = np.stack([se2(1.0, 0.0, 0.1)] * 12)
    rel[5], rel[8] = se2(0.8, 0.2, 0.3), se2(1.1, -0.1, 0.05)
    ok = np.ones(12, bool)
    ok[[3, 4, 7, 11]] = False  # a stretch of two, one beside a prediction, the last
    table = _with_reasons(_links_table(rel, ok), {6: "predicted from the neighbouring links (line fit 0.90, matched "
                                                      "0.80)"})
    bridged, count = bridge_links(table)
    out = np.array(bridged.column("relative_pose").to_pylist()).reshape(-1, 4, 4)
    assert count == 4 and bridged.column("ok").to_pylist() == [True] * 12
    for row in (3, 4):  # the mean of links 2 and 5, on either side of the stretch
        np.testing.assert_allclose(co.to_3x3(out[row]), se2(0.9, 0.1, 0.2), atol=1e-9)
    for row in (7, 11):  # one measured neighbour each: link 6 is a guess itself
        np.testing.assert_allclose(co.to_3x3(out[row]), rel[row + 1 if row == 7 else row - 1], atol=1e-9)
    assert bridged.column("reason")[3].as_py() == f"{BRIDGED_REASON} (weak)"
    assert is_bridged(bridged).tolist() == [r in (3, 4, 7, 11) for r in range(12)]
    assert is_predicted(bridged).tolist() == [r in (3, 4, 6, 7, 11) for r in range(12)]
    held = ~np.isin(np.arange(12), [3, 4, 7, 11])
    np.testing.assert_allclose(out[held], np.array(table.column("relative_pose").to_pylist()).reshape(-1, 4, 4)[held])
    pq.write_table(bridged, tmp_path / "temporal_checks.parquet")  # the pose graph gives them a guess's noise
    kinds = predicted_steps("registrations", tmp_path, 13)  # the kind of the step into each frame
    assert np.flatnonzero(kinds).tolist() == [4, 5, 7, 8, 12]
    assert kinds[7] == STEP_PREDICTED and (kinds[[4, 5, 8, 12]] == STEP_BRIDGED).all()
    # across a run's end (no link between frames 2 and 3) nothing is borrowed; with no measured link, no bridge
    split = _links_table(rel[:4], np.array([True, True, False, False]))
    split = split.set_column(0, "src", pa.array([0, 1, 3, 4], split.schema.field("src").type))
    assert bridge_links(split)[1] == 0
    assert bridge_links(_links_table(rel[:3], np.zeros(3, bool)))[1] == 0


def test_the_step_prior_does_not_move_a_robot_that_stood_still():
    # a corridor with door frames every 4 m: the robot drives 1 m steps, then stands at x = 20 for 5 scans;
    # the frames the robot sees pin the standing links at zero, so the prior toward 1 m must leave them
    stubs = [(x, side * 1.5, x, side * 1.1) for x in range(-40, 80, 4) for side in (-1, 1)]
    walls = np.array([(-60.0, -1.5, 80.0, -1.5), (-60.0, 1.5, 80.0, 1.5), *stubs])
    xs = [float(x) for x in range(21)] + [20.0] * 5
    ranges = [ray_cast(x, 0.0, 0.0, walls, max_range=8.0) for x in xs]
    store = _planar_store(ranges)
    rel = np.stack([se2(b - a, 0.0, 0.0) for a, b in zip(xs[:-1], xs[1:])])
    margin = np.where(np.arange(len(rel)) < 20, 0.3, 0.01)
    refined, summary = apply_step_prior(store, _links_table(rel, np.ones(len(rel), bool), margin), weight=1.0)
    poses = np.array(refined.column("relative_pose").to_pylist()).reshape(-1, 4, 4)
    np.testing.assert_allclose(poses[20:, 0, 3], 0.0, atol=0.05)
    assert summary["links_kept_against_step_prior"] >= 1


def test_polish_slides_a_pose_along_a_corridor_back_onto_its_door_frames():
    # a corridor with door frames at irregular spacing: along it only the frames fix the pose; a pose 3
    # voxels off along the corridor (the likelihood field's plateau) is slid back, and a right pose stays
    stubs = [(x, side * 1.5, x, side * 1.1) for x, side in [(-3.3, 1), (-1.2, -1), (0.7, 1), (2.9, -1), (4.4, 1),
                                                            (6.8, -1), (8.1, 1)]]
    walls = np.array([(-30.0, -1.5, 30.0, -1.5), (-30.0, 1.5, 30.0, 1.5), *stubs])
    ranges = [ray_cast(x, 0.0, 0.0, walls, beams=361, max_range=8.0) for x in (0.0, 0.4)]
    p = _params(ranges)
    map_xy, query_xy = (voxelise_xy(scan_points(r)[:, :2], p.inlier_distance / 2) for r in ranges)
    fld = co.likelihood_field(map_xy, p)
    truth = se2(0.4, 0.0, 0.0)
    np.testing.assert_allclose(np.abs(co.weakest_direction(query_xy, fld, truth, p.inlier_distance)), [1, 0], atol=0.05)
    off = truth.copy()
    off[0, 2] += 1.5 * p.inlier_distance
    polished = co.polish(query_xy, fld, off, p)
    assert abs(polished[0, 2] - 0.4) < 0.2 * p.inlier_distance < abs(off[0, 2] - 0.4)
    assert abs(co.polish(query_xy, fld, truth, p)[0, 2] - 0.4) < 0.2 * p.inlier_distance


def _corridor_view(x: float, walls: np.ndarray) -> np.ndarray:
    """What the submap of a robot passing (x, 0) along a corridor holds, in its frame: scans both ways from
    every half metre within 3 m."""
    views = []
    for step in np.arange(-3.0, 3.01, 0.5):
        for yaw in (0.0, math.pi):
            points = scan_points(ray_cast(x + step, 0.0, yaw, walls, beams=361, max_range=12.0))[:, :2]
            views.append(points * (1.0 if yaw == 0.0 else -1.0) + [step, 0.0])
    return voxelise_xy(np.concatenate(views), 0.1)


def test_a_pair_slid_along_a_corridor_fits_better_beyond_the_search_window():
    # the same path seen from 6 m apart: the search within +- 2.5 m can only slide one view onto the
    # other to a lesser fit, and the wider search near its heading finds the pose 6 m away, which fits better; a
    # pair 0.4 m apart keeps its pose (the wider search finds the same one)
    from schemas.config import VerifyConfig
    from stages.geometry.paircheck2d import slide_check

    rng = np.random.default_rng(3)
    walls = []  # each side: stretches 1-3 m long set back 1.2-2.2 m from the axis (a path between buildings)
    for side in (-1.0, 1.0):
        ends = np.r_[-30.0, np.cumsum(rng.uniform(1.0, 3.0, 30)) - 30.0]
        walls += [(a, side * d, b, side * d) for a, b, d in zip(ends[:-1], ends[1:], rng.uniform(1.2, 2.2, 30))]
    walls = np.asarray(walls)
    views = [_corridor_view(x, walls) for x in (0.0, 0.4, 6.0)]
    ranges = [ray_cast(x, 0.0, 0.0, walls, beams=361, max_range=12.0) for x in (0.0, 0.4, 6.0)]
    p = _params(ranges)
    fld = co.likelihood_field(views[0], p)
    found = [co.match(co.prepare_query(v, p), fld, p) for v in views[1:]]
    assert abs(found[0]["pose"][0, 2] - 0.4) < p.inlier_distance
    assert np.abs(found[1]["pose"][:2, 2]).max() <= p.window + 2 * p.resolution  # slid within the window
    store = SimpleNamespace(frame=views.__getitem__, params=p)
    defaults = VerifyConfig()
    slid, gain, distance = slide_check(store, np.array([[0, 1], [0, 2]]),
                                       np.stack([co.to_4x4(f["pose"]) for f in found]), defaults.slide_window,
                                       defaults.slide_margin)
    assert abs(distance[1] - 6.0) < p.inlier_distance and gain[1] > defaults.slide_margin
    assert distance[0] <= defaults.search_window or gain[0] <= defaults.slide_margin
    assert slid.tolist() == [False, True]


def test_too_few_points_is_a_reason_not_a_crash(world):
    p = _params(world[2])
    res = co.match(co.prepare_query(np.zeros((3, 2)), p), co.likelihood_field(np.zeros((0, 2)), p), p)
    assert not res["ok"] and res["reason"].startswith("too few points")


def test_null_pairs_and_threshold():
    runs = np.zeros(100, np.int64)
    far = null_pairs(runs, 5, 50, seed=1, kind="far")
    assert len(far) == 50 and np.all(far[:, 1] - far[:, 0] > 10)
    mirror_far = null_pairs(runs, 5, 50, seed=1, kind="mirror-far")  # the same far pairs, checked mirrored
    np.testing.assert_array_equal(mirror_far, far)
    mirror = null_pairs(runs, 5, 50, seed=1, kind="mirror")
    gaps = mirror[:, 1] - mirror[:, 0]
    assert len(mirror) == 50 and (gaps <= 5).sum() == 25 and np.all((gaps <= 5) | (gaps > 10))
    np.testing.assert_array_equal(null_pairs(runs, 5, 50, seed=1), mirror)  # seeded
    scores = np.linspace(0, 1, 101)
    assert null_threshold(scores, 0.1) == pytest.approx(0.9)
    assert null_threshold(np.zeros(0), 0.1) == math.inf


def test_failure_warning_names_the_reason_and_the_setting():
    line = failure_warning("calibrate", 30, 100, {"too few points": 50, "weak registration": 3})
    assert "30 of 100" in line and "too few points" in line and "ingest.planar_voxel" in line
    assert failure_warning("calibrate", 10, 100, {"too few points": 10}) is None


class _Env(SimpleNamespace):
    pass


def _env(spec=None):
    log = logging.getLogger("test_correlative")
    return _Env(executor=SimpleNamespace(map=lambda fn, items: [fn(x) for x in items]),
                progress=lambda it, total=None, desc="": it, log=log, dataset=spec, epoch=1, elapsed=lambda: 1.0)


def test_stages_calibrate_and_verify_a_2d_laser_log(world, tmp_path, caplog):
    """ingest -> calibrate -> verify on a synthetic CARMEN log: revisits from the opposite heading verified
    with the right pose, far pairs rejected."""
    from schemas.config import PipelineConfig
    from stages import calibrate, ingest, verify
    from stages.io.dataset import open_dataset

    _, poses, scans = world
    lines = []
    for k, ((x, y, t), r) in enumerate(zip(poses, scans)):
        lines.append(f"FLASER {len(r)} " + " ".join(f"{v:.3f}" for v in r) + f" {x} {y} {t} {x} {y} {t} {k} h {k}")
    log = tmp_path / "synthetic.log.gz"
    log.write_bytes(gzip.compress(("\n".join(lines) + "\n").encode()))
    spec = open_dataset(log)
    conf = PipelineConfig().model_dump()
    conf["ingest"]["min_spacing"] = 0.0
    conf["verify"]["planar_null_pairs"] = 100
    conf["verify"]["false_accept_rate"] = 0.01
    frames, cal, ver = tmp_path / "frames", tmp_path / "cal", tmp_path / "ver"
    for d in (frames, cal, ver):
        d.mkdir()
    ingest.main(conf, {}, frames, _env(spec))
    meta = json.loads((frames / "meta.json").read_text())
    assert meta["sensor_settings"]["planar"] and meta["sensor_settings"]["voxel"] < 0.3
    summary = calibrate.main(conf, {"frames": frames}, cal, _env())
    assert summary["matcher"] == "correlative" and summary["frames_unlinked"] == 0
    assert summary["links_bridged"] == sum(summary["link_failures"].values())  # every failed link, still counted
    n = len(poses)
    half = n // 2
    xy = poses[:, :2]
    true = [(i, j) for i in range(half) for j in range(half + 10, n) if np.hypot(*(xy[i] - xy[j])) < 0.6][::3]
    false = [(i, j) for i in range(0, half, 2) for j in range(half + 10, n, 5) if np.hypot(*(xy[i] - xy[j])) > 6]
    pairs = np.array(true + false + [(20, 23)])  # the last: near in time, the submaps share scans
    pq.write_table(pa.table({"src": pairs[:, 0], "dst": pairs[:, 1],
                             "feature_distance": np.zeros(len(pairs), np.float32)}), tmp_path / "candidates.parquet")
    out = verify.main(conf, {"frames": frames, "candidates": tmp_path, "calibration": cal}, ver, _env())
    table = pq.read_table(ver / "verified.parquet").to_pandas()
    accepted = table.accepted.values
    assert not table.ok.values[-1] and table.reason.values[-1].startswith("submaps share scans")
    pairs, table, accepted = pairs[:-1], table.iloc[:-1], accepted[:-1]
    is_true = np.arange(len(pairs)) < len(true)
    assert out["matcher"] == "correlative" and len(true) >= 5 and len(false) >= 20
    rel = np.stack(table.relative_pose.values).reshape(-1, 4, 4)
    gt = np.stack([se2_inv(se2(*poses[a])) @ se2(*poses[b]) for a, b in pairs])
    pose_ok = np.hypot(rel[:, 0, 3] - gt[:, 0, 2], rel[:, 1, 3] - gt[:, 1, 2]) < 0.3
    assert pose_ok[is_true].mean() >= 0.8  # the matcher finds the opposite-heading revisits
    # the mirror null of this rather symmetric ring of corridors sets a strict threshold, and the margin score
    # rejects the revisits whose corridor also fits slid along itself: a share of the revisits passes (0.23
    # here; 0.3 or more on likelihood alone), hardly any far pair does, and every accepted revisit carries
    # the right pose
    assert accepted[is_true].mean() >= 0.2 and accepted[~is_true].mean() <= 0.05
    assert pose_ok[is_true & accepted].all()
    assert (table.threshold.values == table.threshold.values[0]).all()  # one threshold per sequence
    assert not table.accepted_by_prior.any()  # no candidate carries a predicted pose
    # every pair that passed was searched again over verify.slide_window; those that fit better beyond the
    # search window are rejected and say so
    slid = table.reason.values == verify.SLID
    assert (table.slide_gain.notna().values == (accepted | slid)).all() and out["rejected_slid"] == slid.sum()
    assert (table.slide_gain.values[slid] > conf["verify"]["slide_margin"]).all()

    # verify.prior_check: the same pairs with the pose a propagation would predict (the true one for the
    # revisits, 0.4 m off it; for the far pairs the pose of one of the revisits: a wrong prediction)
    offset = se2(0.4, 0.0, 0.0)
    predicted = np.concatenate([gt[is_true] @ offset, gt[np.arange(len(false)) % len(true)]])
    lifted = np.tile(np.eye(4), (len(pairs), 1, 1))
    lifted[:, :2, :2], lifted[:, :2, 3] = predicted[:, :2, :2], predicted[:, :2, 2]
    pq.write_table(pa.table({"src": pairs[:, 0], "dst": pairs[:, 1], "feature_distance": np.zeros(len(pairs),
                             np.float32), "predicted_pose": pa.array(list(lifted.reshape(-1, 16)),
                                                                     pa.list_(pa.float64(), 16))}),
                   tmp_path / "candidates.parquet")
    prior = tmp_path / "ver_prior"
    prior.mkdir()
    verify.main(conf, {"frames": frames, "candidates": tmp_path, "calibration": cal}, prior, _env())
    with_prior = pq.read_table(prior / "verified.parquet").to_pandas()
    by_prior = with_prior.accepted_by_prior.values
    assert (with_prior.accepted.values == (accepted | by_prior)).all() and not (by_prior & accepted).any()
    # more revisits pass (here 6 of 13 against 3), each with the right pose; a far pair landing on a wrong
    # prediction that is the typical revisit pose of this ring passes as rarely as under the margin (2 of 137)
    assert with_prior.accepted.values[is_true].mean() > accepted[is_true].mean()
    assert pose_ok[by_prior & is_true].all() and by_prior[~is_true].mean() <= 0.05

    # verify.graph_check = weak: pairs between the null's threshold and its far half's are kept only when the
    # robust pose graph of the odometry and the closures keeps them (the plan passes the consistency settings)
    from pipeline.plan import SEED_CHECK_KEYS
    from stages import temporal

    labels, weak_out = tmp_path / "labels", tmp_path / "ver_weak"
    for d in (labels, weak_out):
        d.mkdir()
    env = _env(spec)
    env.dataset_root = spec.root
    temporal.main(conf, {"frames": frames}, labels, env)
    check = {**{k: conf["consistency"][k] for k in SEED_CHECK_KEYS}, "odometry": "registrations", "min_fitness": 0.5}
    # one graph judging the weak pairs with the others (graph_weak = together); after: below
    weak_conf = {**conf, "closure_check": check,
                 "verify": {**conf["verify"], "graph_check": "weak", "graph_weak": "together"}}
    inputs = {"frames": frames, "candidates": tmp_path, "calibration": cal, "labels": labels}
    pq.write_table(pa.table({"src": pairs[:, 0], "dst": pairs[:, 1],
                             "feature_distance": np.zeros(len(pairs), np.float32)}), tmp_path / "candidates.parquet")
    summary = verify.main(weak_conf, inputs, weak_out, _env())
    weak_table = pq.read_table(weak_out / "verified.parquet").to_pandas()
    limits = json.loads((cal / "null_thresholds.json").read_text())
    assert limits["margin_far"] <= limits["margin"]
    # the weak pairs' threshold: the far half's margins at verify.graph_false_accept_rate
    far = far_apart(null_pairs(np.zeros(n, np.int64), NULL_NEAR_WINDOW, 100, NULL_SEED), NULL_NEAR_WINDOW)
    rate = conf["verify"]["graph_false_accept_rate"]
    assert limits["margin_far"] == pytest.approx(np.quantile(np.load(cal / "null_margin.npy")[far], 1 - rate))
    weak = weak_table.weak.values
    slid_now = weak_table.reason.values == verify.SLID
    expected = weak_table.ok.values & (weak_table.margin.values >= limits["margin_far"]) & ~accepted
    assert (weak == (expected & ~slid_now)).all()
    assert (weak_table.accepted.values == (accepted | (weak & weak_table.accepted.values))).all()
    refused = weak & ~weak_table.accepted.values
    assert (weak_table.reason.values[refused] == verify.WEAK_INCONSISTENT).all()
    assert 1 <= summary["weak_pairs"] == weak.sum() and summary["weak_confirmed"] == (weak & weak_table.accepted.values).sum()
    assert pose_ok[weak & weak_table.accepted.values].all()
    # the pose graph itself: the revisits as weak pairs with their true poses are kept, two of them moved 4 m
    # along the path (a look-alike stretch) and one turned about are not
    rows = np.flatnonzero(is_true)
    true_poses = np.tile(np.eye(4), (len(rows), 1, 1))
    true_poses[:, :2, :2], true_poses[:, :2, 3] = gt[rows, :2, :2], gt[rows, :2, 2]
    wrong = np.array([1, 4, 7]) % len(rows)
    true_poses[wrong[:2], :3, 3] += true_poses[wrong[:2], :3, 0] * 4.0
    true_poses[wrong[2], :2, :2] *= -1.0
    confirmed, _ = verify.graph_keeps(check, inputs, pairs[rows], true_poses, np.ones(len(rows), bool))
    assert not confirmed[wrong].any() and np.delete(confirmed, wrong).all()
    # graph_check = all: the pairs above the threshold must be kept by the graph too
    every_out = tmp_path / "ver_all"
    every_out.mkdir()
    every_conf = {**weak_conf, "verify": {**conf["verify"], "graph_check": "all", "graph_weak": "together"}}
    every = verify.main(every_conf, inputs, every_out, _env())
    every_table = pq.read_table(every_out / "verified.parquet").to_pandas()
    refused = weak_table.accepted.values & ~every_table.accepted.values
    assert not (every_table.accepted.values & ~weak_table.accepted.values).any()
    assert (every_table.reason.values[refused & ~weak] == verify.INCONSISTENT).all()
    assert every["graph_refused"] == (refused & ~weak).sum()
    # graph_weak = after (the default): the pairs above the threshold as under all; the weak ones judged after,
    # against them
    after_out = tmp_path / "ver_after"
    after_out.mkdir()
    after_conf = {**weak_conf, "verify": {**conf["verify"], "graph_check": "all", "graph_weak": "after"}}
    after = verify.main(after_conf, inputs, after_out, _env())
    after_table = pq.read_table(after_out / "verified.parquet").to_pandas()
    weak_after = after_table.weak.values
    assert (weak_after == weak).all() and after["weak_pairs"] == weak.sum()
    refused_weak = weak_after & ~after_table.accepted.values
    untied = after_table.reason.values == verify.WEAK_UNTIED
    assert np.isin(after_table.reason.values[refused_weak], [verify.WEAK_INCONSISTENT, verify.WEAK_UNTIED]).all()
    assert not (untied & ~refused_weak).any() and after["weak_untied"] == untied.sum()
    assert pose_ok[after_table.accepted.values].all()


def test_real_carmen_scans_get_a_usable_voxel():
    log = CARMEN / "aces-corrected.log.gz"
    if not log.is_file():
        pytest.skip(f"real data not present at {log}")
    from stages.io.carmen import _parse_carmen_log

    points = [s[0] for s in _parse_carmen_log(log)]
    derived = derive_settings(measure_scans(points), points)
    assert derived["planar"] and 0.05 < derived["voxel"] < 0.2 and derived["points_after_voxel"] > 80


def test_null_score_both_rejects_a_pair_whose_likelihood_fails():
    """verify.null_score = both: a pair passing on its margin but below the null's likelihood quantile is
    rejected with that reason; one failing its margin stays rejected with its own reason."""
    from stages.verify import accept_planar_both

    margin_passed = np.array([True, True, False, True])
    likelihood = np.array([0.80, 0.50, 0.90, 0.70])
    why = np.array(["", "", "below threshold", ""], dtype=object)
    accepted, reasons = accept_planar_both(margin_passed, likelihood, 0.70, why)
    assert accepted.tolist() == [True, False, False, True]  # 0.70 reaches the threshold
    assert reasons[1].startswith("below likelihood threshold") and reasons[2] == "below threshold"
    assert reasons[0] == reasons[3] == ""


def test_null_score_both_in_the_stages(world, tmp_path):
    """calibrate records both null thresholds; verify under null_score = both accepts exactly the pairs whose
    margin and likelihood each reach their threshold, and records both per pair."""
    from schemas.config import PipelineConfig
    from stages import calibrate, ingest, verify
    from stages.io.dataset import open_dataset

    _, poses, scans = world
    lines = [f"FLASER {len(r)} " + " ".join(f"{v:.3f}" for v in r) + f" {x} {y} {t} {x} {y} {t} {k} h {k}"
             for k, ((x, y, t), r) in enumerate(zip(poses, scans))]
    log = tmp_path / "synthetic.log.gz"
    log.write_bytes(gzip.compress(("\n".join(lines) + "\n").encode()))
    spec = open_dataset(log)
    conf = PipelineConfig().model_dump()
    conf["ingest"]["min_spacing"] = 0.0
    conf["verify"].update(planar_null_pairs=100, false_accept_rate=0.01, null_score="both")
    frames, cal, ver = tmp_path / "frames", tmp_path / "cal", tmp_path / "ver"
    for d in (frames, cal, ver):
        d.mkdir()
    ingest.main(conf, {}, frames, _env(spec))
    summary = calibrate.main(conf, {"frames": frames}, cal, _env())
    limits = json.loads((cal / "null_thresholds.json").read_text())
    assert summary["null_score"] == "both" and summary["score"] == "margin"
    assert summary["null_threshold_likelihood"] == pytest.approx(limits["likelihood"], abs=1e-4)
    assert summary["null_threshold_margin"] == pytest.approx(limits["margin"], abs=1e-4)
    assert summary["null_threshold"] == pytest.approx(limits["margin"], abs=1e-4)  # the score is the margin
    assert set(summary["null_quantiles_likelihood"]) == set(summary["null_quantiles_margin"])
    assert limits["likelihood"] > limits["margin"] > 0
    n, half = len(poses), len(poses) // 2
    pairs = np.array([(i, j) for i in range(0, half, 2) for j in range(half + 10, n, 4)])
    pq.write_table(pa.table({"src": pairs[:, 0], "dst": pairs[:, 1],
                             "feature_distance": np.zeros(len(pairs), np.float32)}), tmp_path / "candidates.parquet")
    verify.main(conf, {"frames": frames, "candidates": tmp_path, "calibration": cal}, ver, _env())
    t = pq.read_table(ver / "verified.parquet").to_pandas()
    assert np.allclose(t.score, t.margin) and (t.likelihood[t.ok] >= t.margin[t.ok]).all()
    margin_ok = t.ok & (t.margin >= t.threshold)
    expected = margin_ok & (t.likelihood >= limits["likelihood"])
    assert (t.accepted == expected).all() and t.accepted.any()
    dropped = margin_ok & ~expected  # margin passed, likelihood did not
    assert dropped.any(), "no pair on this log tests the likelihood condition"
    assert t.reason[dropped].str.startswith("below likelihood threshold").all()
    assert np.allclose(t.threshold_likelihood, limits["likelihood"])
