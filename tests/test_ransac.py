"""Panorama verification: keypoints on the seam, bearing convention, heading recovery, RANSAC on a room.

The scenes are rendered here: a ray-cast equirectangular panorama of a box room whose walls, floor and
ceiling carry random textures (rectangles, checkers, noise). The renderer is written from the convention
(not from stages.geometry.orb), and one test checks it against np.roll so the translation test means something.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from stages.geometry.orb import heading_peaks, panorama_keypoints, pixel_to_bearing, square_pixel_vertical_fov
from stages.geometry.panorama import VERDICTS, verify_panorama_pair

ROOM_MIN = np.array([-4.0, -3.0, 0.0])
ROOM_MAX = np.array([4.0, 3.0, 3.0])
TEXEL = 0.02  # metres per texture pixel


def _face_texture(rng: np.random.Generator, size_m: tuple[float, float]) -> np.ndarray:
    rows, cols = int(size_m[0] / TEXEL) + 1, int(size_m[1] / TEXEL) + 1
    tex = np.full((rows, cols), rng.uniform(70, 180))
    yy, xx = np.mgrid[0:rows, 0:cols]
    for _ in range(int(rows * cols / 900)):
        h, w = rng.integers(6, 60, size=2)
        r0, c0 = rng.integers(0, rows), rng.integers(0, cols)
        patch = (slice(r0, r0 + h), slice(c0, c0 + w))
        kind = rng.integers(0, 3)
        if kind == 0:
            tex[patch] = rng.uniform(0, 255)
        elif kind == 1:  # checker: high-frequency corners
            period = int(rng.integers(3, 9))
            checker = ((yy[patch] // period + xx[patch] // period) % 2).astype(float)
            tex[patch] = rng.uniform(0, 100) + checker * rng.uniform(100, 155)
        else:
            tex[patch] = rng.uniform(0, 255, size=tex[patch].shape)
    return tex


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def make_room(seed: int) -> list[np.ndarray]:
    """Textures of the 6 faces: -x, +x (y,z), -y, +y (x,z), floor, ceiling (x,y)."""
    rng = np.random.default_rng(seed)
    size = ROOM_MAX - ROOM_MIN
    dims = [(size[2], size[1])] * 2 + [(size[2], size[0])] * 2 + [(size[1], size[0])] * 2
    return [_face_texture(rng, d) for d in dims]


def render_panorama(room, position, yaw, height=128, width=512, vertical_fov=None, supersample=2,
                    pitch=0.0) -> np.ndarray:
    """Gray uint8 equirectangular view of the room from `position` with heading `yaw` (sensor z up, or
    tilted by `pitch` about its y axis first: sensor-to-world rotation Rz(yaw) @ Ry(pitch))."""
    vertical_fov = min(math.pi, 2 * math.pi * height / width) if vertical_fov is None else vertical_fov
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    u = (np.arange(width)[None, :, None, None] + offsets[None, None, None, :])
    v = (np.arange(height)[:, None, None, None] + offsets[None, None, :, None])
    az = math.pi - 2 * math.pi * (u + 0.5) / width  # the project's column convention
    el = (0.5 - (v + 0.5) / height) * vertical_fov
    az, el = np.broadcast_arrays(az, el)
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    dirs = dirs @ (_rot_z(yaw) @ _rot_y(pitch)).T
    pos = np.asarray(position, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(dirs > 0, ROOM_MAX, ROOM_MIN)
        dist = np.where(np.abs(dirs) > 1e-12, (bound - pos) / dirs, np.inf)
    axis = np.argmin(dist, axis=-1)
    hit = pos + np.take_along_axis(dist, axis[..., None], -1) * dirs
    positive = np.take_along_axis(dirs, axis[..., None], -1)[..., 0] > 0
    face = axis * 2 + positive
    out = np.zeros(face.shape)
    coords = {0: (2, 1), 1: (2, 0), 2: (1, 0)}  # axis -> (row coordinate, column coordinate)
    for f in range(6):
        sel = face == f
        rc, cc = coords[f // 2]
        tex = room[f]
        r = np.clip(((hit[..., rc][sel] - ROOM_MIN[rc]) / TEXEL).astype(int), 0, tex.shape[0] - 1)
        c = np.clip(((hit[..., cc][sel] - ROOM_MIN[cc]) / TEXEL).astype(int), 0, tex.shape[1] - 1)
        out[sel] = tex[r, c]
    return np.clip(out.mean(axis=(2, 3)), 0, 255).astype(np.uint8)


def _angle_diff_deg(a: float, b: float) -> float:
    return abs(math.degrees(math.atan2(math.sin(a - b), math.cos(a - b))))


@pytest.fixture(scope="module")
def room():
    return make_room(seed=7)


@pytest.fixture(scope="module")
def centre_view(room):
    image = render_panorama(room, (0.3, -0.2, 1.4), yaw=0.4)
    return image, panorama_keypoints(image)


# --------------------------------------------------------------------------------------------- bearings
def test_pixel_to_bearing_follows_the_column_and_row_convention():
    width, height = 512, 128
    half_pixel = math.pi / width  # column centres are half a pixel off the exact axes
    f = pixel_to_bearing(np.array([[width / 2, height / 2 - 0.5], [width / 4, height / 2 - 0.5],
                                   [0, height / 2 - 0.5], [3 * width / 4 - 0.5, height / 2 - 0.5],
                                   [width / 2 - 0.5, -0.5]]), width, height)
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(f[0], [1, 0, 0], atol=half_pixel)  # centre column looks forward (+x)
    np.testing.assert_allclose(f[1], [0, 1, 0], atol=3 * half_pixel)  # W/4 looks left (+y)
    np.testing.assert_allclose(f[2], [-1, 0, 0], atol=half_pixel)  # u = 0 looks backwards
    np.testing.assert_allclose(f[3], [0, -1, 0], atol=1e-12)  # 3W/4 - 0.5 looks exactly right (-y)
    np.testing.assert_allclose(f[4], [0, 0, 1], atol=1e-12)  # top edge looks up with vertical_fov = pi
    # turning left by d shifts content right by d W / 2pi: bearings of shifted columns rotate by -d
    uv = np.random.default_rng(0).uniform([0, 0], [width, height], size=(50, 2))
    shift = 37
    d = shift * 2 * math.pi / width
    rot = np.array([[math.cos(d), math.sin(d), 0], [-math.sin(d), math.cos(d), 0], [0, 0, 1]])
    np.testing.assert_allclose(pixel_to_bearing(uv + [shift, 0], width, height),
                               pixel_to_bearing(uv, width, height) @ rot.T, atol=1e-12)


def test_renderer_agrees_with_the_roll_convention(room):
    # The test scenes must follow the project convention, or the translation test checks nothing.
    width = 512
    shift = 64
    base = render_panorama(room, (0.0, 0.0, 1.5), yaw=0.0, width=width)
    turned = render_panorama(room, (0.0, 0.0, 1.5), yaw=shift * 2 * math.pi / width, width=width)
    assert np.mean(np.abs(turned.astype(int) - np.roll(base, shift, axis=1).astype(int))) < 1.0
    assert np.mean(np.abs(turned.astype(int) - base.astype(int))) > 10.0


# -------------------------------------------------------------------------------------------- keypoints
def test_keypoints_shapes_and_blank_image():
    xy, desc = panorama_keypoints(np.full((128, 512), 120, np.uint8))
    assert xy.shape == (0, 2) and xy.dtype == np.float32
    assert desc.shape == (0, 32) and desc.dtype == np.uint8
    xy, desc = panorama_keypoints(np.zeros((4, 4), np.uint8))
    assert xy.shape == (0, 2) and desc.shape == (0, 32)


def test_keypoints_cover_the_seam_and_follow_a_roll(centre_view):
    image, (xy, desc) = centre_view
    height, width = image.shape
    assert 300 <= len(xy) <= 1000 and desc.shape == (len(xy), 32)
    assert xy[:, 0].min() >= 0 and xy[:, 0].max() < width
    near_seam = np.sum((xy[:, 0] < 16) | (xy[:, 0] >= width - 16))
    # without circular padding ORB finds nothing within 31 px of the left/right edges
    assert near_seam >= 0.3 * len(xy) * 32 / width
    assert np.sum(xy[:, 1] < 16) > 0  # top rows too (reflect padding)
    # the keypoints of a rolled image are the rolled keypoints
    shift = width // 2 + 3
    xy_rolled, _ = panorama_keypoints(np.roll(image, shift, axis=1))
    moved = np.mod(xy + [shift, 0], [width, 1e9])
    gap = np.abs(moved[:, None, :] - xy_rolled[None, :, :])
    gap[..., 0] = np.minimum(gap[..., 0], width - gap[..., 0])
    found = (np.hypot(gap[..., 0], gap[..., 1]).min(axis=1) < 1.5).mean()
    assert found > 0.85


def test_keypoints_reject_a_non_image():
    from schemas.errors import DatasetError

    with pytest.raises(DatasetError):
        panorama_keypoints(np.zeros((4, 4, 4, 4), np.uint8))
    with pytest.raises(DatasetError):
        panorama_keypoints(np.zeros((64, 64), np.float32))


# ------------------------------------------------------------------------------------ heading / RANSAC
@pytest.mark.parametrize("heading_deg", [37.0, 90.0, 180.0, -123.0])
def test_pure_heading_change_is_recovered(centre_view, heading_deg):
    image, (xy_a, desc_a) = centre_view
    height, width = image.shape
    shift = int(round(heading_deg * width / 360.0))
    true_yaw = shift * 2 * math.pi / width
    xy_b, desc_b = panorama_keypoints(np.roll(image, shift, axis=1))
    result = verify_panorama_pair(xy_a, desc_a, xy_b, desc_b, width, height)
    assert result["ok"], result["reason"]
    assert result["reason"] == ""
    assert _angle_diff_deg(result["yaw"], true_yaw) < 2.0
    assert -math.pi < result["yaw"] <= math.pi
    assert result["model"] == "rotation"
    assert np.all(result["transform"][:3, 3] == 0.0)  # pure rotation: translation not observable
    assert result["inliers"] >= 0.8 * result["matches"] and result["matches"] >= 100
    assert result["inlier_sectors"] >= 12
    assert result["inlier_ratio"] == pytest.approx(result["inliers"] / result["matches"])
    assert _angle_diff_deg(result["roll_estimate"], true_yaw) < 1.0
    rotation = result["transform"][:3, :3]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)


def test_heading_peaks_reads_the_mode_of_column_shifts():
    rng = np.random.default_rng(1)
    width = 400
    u_a = rng.uniform(0, width, 300)
    u_b = np.concatenate([u_a[:200] + 50 + rng.normal(0, 0.5, 200), rng.uniform(0, width, 100)])
    u_b = np.mod(u_b, width)
    peaks = heading_peaks(u_a, u_b, width)
    assert _angle_diff_deg(peaks[0], 50 * 2 * math.pi / width) < 0.5
    assert len(heading_peaks(np.zeros(0), np.zeros(0), width)) == 0


def _pose(position, yaw):
    pose = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = position
    return pose


def test_translation_with_a_large_heading_change(room):
    pos_a, yaw_a = np.array([0.2, 0.1, 1.5]), 0.3
    pos_b, yaw_b = pos_a + 0.5 * np.array([math.cos(1.0), math.sin(1.0), 0.0]), 0.3 + math.radians(120)
    image_a = render_panorama(room, pos_a, yaw_a)
    image_b = render_panorama(room, pos_b, yaw_b)
    height, width = image_a.shape
    relative = np.linalg.inv(_pose(pos_a, yaw_a)) @ _pose(pos_b, yaw_b)
    result = verify_panorama_pair(*panorama_keypoints(image_a), *panorama_keypoints(image_b), width, height)
    assert result["ok"], result["reason"]
    assert _angle_diff_deg(result["yaw"], math.radians(120)) < 3.0
    assert result["inliers"] >= 60 and result["inlier_sectors"] >= 8
    assert result["model"].startswith("essential")
    direction = result["transform"][:3, 3]
    true_direction = relative[:3, 3] / np.linalg.norm(relative[:3, 3])
    assert np.linalg.norm(direction) == pytest.approx(1.0)
    assert math.degrees(math.acos(np.clip(direction @ true_direction, -1, 1))) < 10.0


def test_tilted_sensor_and_height_change_use_the_free_model(room):
    # 5 deg pitch and 0.2 m up: the planar model cannot explain this pair, the free 5-DoF one must
    pos_a, pos_b = np.array([0.2, 0.1, 1.5]), np.array([0.6, 0.4, 1.7])
    image_a = render_panorama(room, pos_a, 0.3)
    image_b = render_panorama(room, pos_b, 2.4, pitch=math.radians(5.0))
    height, width = image_a.shape
    pose_a, pose_b = np.eye(4), np.eye(4)
    pose_a[:3, :3], pose_a[:3, 3] = _rot_z(0.3), pos_a
    pose_b[:3, :3], pose_b[:3, 3] = _rot_z(2.4) @ _rot_y(math.radians(5.0)), pos_b
    relative = np.linalg.inv(pose_a) @ pose_b
    result = verify_panorama_pair(*panorama_keypoints(image_a), *panorama_keypoints(image_b), width, height)
    assert result["ok"] and result["model"] == "essential-general"
    rotation_error = np.clip((np.trace(relative[:3, :3].T @ result["transform"][:3, :3]) - 1) / 2, -1, 1)
    assert math.degrees(math.acos(rotation_error)) < 2.0
    assert _angle_diff_deg(result["yaw"], math.atan2(relative[1, 0], relative[0, 0])) < 3.0
    true_direction = relative[:3, 3] / np.linalg.norm(relative[:3, 3])
    assert math.degrees(math.acos(np.clip(result["transform"][:3, 3] @ true_direction, -1, 1))) < 10.0


def test_random_keypoints_never_raise():
    rng = np.random.default_rng(5)
    for trial in range(40):
        n_a, n_b = rng.integers(0, 60, size=2)
        xy_a = rng.uniform(0, [512, 128], size=(n_a, 2)).astype(np.float32)
        xy_b = rng.uniform(0, [512, 128], size=(n_b, 2)).astype(np.float32)
        desc_a = rng.integers(0, 256, size=(n_a, 32), dtype=np.uint8)
        desc_b = desc_a[rng.integers(0, max(n_a, 1), size=n_b)] if n_a and trial % 2 else \
            rng.integers(0, 256, size=(n_b, 32), dtype=np.uint8)
        result = verify_panorama_pair(xy_a, desc_a, xy_b, desc_b, 512, 128, min_matches=4, seed=trial)
        assert isinstance(result["ok"], bool) and (result["ok"] or result["reason"])
        assert result["transform"].shape == (4, 4) and np.all(np.isfinite(result["transform"]))
        assert -math.pi < result["yaw"] <= math.pi


def test_unrelated_images_are_rejected(room):
    other_room = make_room(seed=99)
    image_a = render_panorama(room, (0.0, 0.0, 1.5), 0.0)
    image_b = render_panorama(other_room, (0.5, 0.5, 1.5), 1.0)
    height, width = image_a.shape
    result = verify_panorama_pair(*panorama_keypoints(image_a), *panorama_keypoints(image_b), width, height)
    assert not result["ok"]
    assert result["reason"] in ("too few matches", "too few inliers")
    assert result["reason"] in VERDICTS  # a verdict (another place), not a pair verify could not score
    assert result["inliers"] < 12
    assert result["inlier_sectors"] < 3


def test_inliers_bunched_in_one_part_of_the_view_are_not_enough(room, centre_view):
    # b shows the same view as a only in a 20 deg window (a tiled wall / repeated patch stand-in)
    image, kp_a = centre_view
    height, width = image.shape
    b = render_panorama(make_room(seed=99), (0.0, 0.0, 1.5), 0.0)
    u0, window = 196, int(width * 20 / 360)
    b[:, u0:u0 + window] = image[:, u0:u0 + window]
    result = verify_panorama_pair(*kp_a, *panorama_keypoints(b), width, height)
    assert result["inliers"] >= 12  # plenty of consistent matches ...
    assert result["inlier_sectors"] <= 2  # ... all in one place
    assert not result["ok"] and result["reason"].startswith("inliers bunched") and result["reason"] in VERDICTS


def test_blank_image_gives_no_keypoints(centre_view):
    image, (xy, desc) = centre_view
    blank_xy, blank_desc = panorama_keypoints(np.zeros_like(image))
    result = verify_panorama_pair(xy, desc, blank_xy, blank_desc, image.shape[1], image.shape[0])
    assert result == {**result, "ok": False, "reason": "no keypoints", "inliers": 0, "matches": 0}
    assert result["reason"] not in VERDICTS  # nothing to match: the pair is unscorable
    assert result["transform"].shape == (4, 4)


def test_degenerate_inputs_never_raise(centre_view):
    image, (xy, desc) = centre_view
    h, w = image.shape
    few = verify_panorama_pair(xy[:5], desc[:5], xy[:5], desc[:5], w, h)
    assert not few["ok"] and few["reason"] == "too few matches"
    bad = verify_panorama_pair(xy, desc[:, :16], xy, desc, w, h)
    assert not bad["ok"] and bad["reason"].startswith("invalid input")
    one = verify_panorama_pair(xy[:1], desc[:1], xy, desc, w, h)
    assert not one["ok"] and one["reason"]
    size = verify_panorama_pair(xy, desc, xy, desc, 0, h)
    assert not size["ok"] and size["reason"].startswith("invalid input")


def test_deterministic_for_a_seed(room):
    image_a = render_panorama(room, (0.0, 0.0, 1.5), 0.0)
    image_b = render_panorama(room, (0.4, -0.3, 1.5), 2.0)
    h, w = image_a.shape
    kp_a, kp_b = panorama_keypoints(image_a), panorama_keypoints(image_b)
    first = verify_panorama_pair(*kp_a, *kp_b, w, h, seed=3)
    again = verify_panorama_pair(*kp_a, *kp_b, w, h, seed=3)
    np.testing.assert_array_equal(first["transform"], again["transform"])
    assert first["inliers"] == again["inliers"] and first["yaw"] == again["yaw"]
    other_seed = verify_panorama_pair(*kp_a, *kp_b, w, h, seed=4)
    assert _angle_diff_deg(other_seed["yaw"], first["yaw"]) < 1.0


def test_square_pixel_fov():
    assert square_pixel_vertical_fov(1024, 512) == pytest.approx(math.pi)
    assert square_pixel_vertical_fov(512, 128) == pytest.approx(math.pi / 2)


def test_parallax_grows_with_the_distance_between_views_whatever_the_heading(room, centre_view):
    # verify reads a panorama pair's distance from it (against temporal neighbours' parallax): it must be
    # ~0 for a pure turn and grow with the baseline, for any heading change
    image, (xy_a, desc_a) = centre_view
    height, width = image.shape
    turned = verify_panorama_pair(xy_a, desc_a, *panorama_keypoints(np.roll(image, 100, axis=1)), width, height)
    assert turned["parallax"] < math.radians(0.5)
    pos_a = np.array([0.3, -0.2, 1.4])
    parallax = []
    for baseline, yaw in [(0.15, 2.0), (0.3, -1.0), (0.6, 0.4 + math.pi)]:
        pos_b = pos_a + baseline * np.array([math.cos(0.7), math.sin(0.7), 0.0])
        result = verify_panorama_pair(xy_a, desc_a, *panorama_keypoints(render_panorama(room, pos_b, yaw)),
                                      width, height)
        assert result["ok"], result["reason"]
        parallax.append(result["parallax"])
    assert parallax[0] < parallax[1] < parallax[2]
    assert math.isnan(verify_panorama_pair(xy_a, desc_a, np.zeros((0, 2)), np.zeros((0, 32), np.uint8),
                                           width, height)["parallax"])
