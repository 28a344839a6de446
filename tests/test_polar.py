"""The polar backbone: polar images of scans, and the cylinder network's exact invariance to sensor turns."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.io.polar import POLAR_CHANNELS, polar_image
from stages.learning.nets import backbone_of, build_network, network_from_spec, network_spec, roll_fraction

RINGS, SECTORS = 12, 36


def _cloud(rng: np.random.Generator, n: int = 4000, planar: bool = False) -> np.ndarray:
    """Points whose azimuths stay clear of sector boundaries, so a turn by whole sectors moves none across one."""
    sector = rng.integers(0, SECTORS, n)
    azimuth = (sector + rng.uniform(0.1, 0.9, n)) * (2 * np.pi / SECTORS)
    r = rng.uniform(1.5, 49.0, n)
    z = np.zeros(n) if planar else rng.uniform(-1.7, 6.0, n)
    return np.stack([r * np.cos(azimuth), r * np.sin(azimuth), z, rng.uniform(0, 1, n)], axis=1)


def _turn(points: np.ndarray, angle: float) -> np.ndarray:
    out = points.copy()
    c, s = np.cos(angle), np.sin(angle)
    out[:, 0], out[:, 1] = c * points[:, 0] - s * points[:, 1], s * points[:, 0] + c * points[:, 1]
    return out


@pytest.mark.parametrize("planar", [False, True])
def test_a_turn_by_whole_sectors_is_a_column_shift(planar):
    cloud = _cloud(np.random.default_rng(1), planar=planar)
    image = polar_image(cloud, RINGS, SECTORS, 1.0, 50.0)
    assert image.shape == (POLAR_CHANNELS, RINGS, SECTORS)
    assert image[0].sum() > 0.5 * RINGS * SECTORS  # the grid is well filled
    for k in (1, 7, 35):
        turned = polar_image(_turn(cloud, k * 2 * np.pi / SECTORS), RINGS, SECTORS, 1.0, 50.0)
        np.testing.assert_allclose(turned, np.roll(image, k, axis=2), atol=1e-6)
    # a turn by half a sector is not a column shift: the test can tell them apart
    half = polar_image(_turn(cloud, np.pi / SECTORS), RINGS, SECTORS, 1.0, 50.0)
    assert not np.allclose(half, image, atol=1e-3)


def test_channels_of_3d_and_2d_scans():
    rng = np.random.default_rng(2)
    image3 = polar_image(_cloud(rng), RINGS, SECTORS, 1.0, 50.0)
    image2 = polar_image(_cloud(rng, planar=True)[:, :3], RINGS, SECTORS, 1.0, 50.0)
    assert image3[1].max() > 1.0  # 3D: heights up to ~7.7 m above the lowest return, / 5 m
    assert 0.0 <= image2[1].min() and image2[1].max() < 1.0  # 2D: position within the ring
    assert image2[3].max() == 0.0  # no intensity column: channel left at zero
    assert np.all(polar_image(np.zeros((0, 3)), RINGS, SECTORS, 1.0, 50.0) == 0)


@pytest.mark.parametrize("pooling", ["netvlad", "fourier"])
def test_descriptor_is_invariant_to_any_whole_sector_turn(pooling):
    torch.manual_seed(0)
    model = build_network("lidar", (8, 16, 32), clusters=4, out_dim=16, input_shape=(POLAR_CHANNELS, RINGS, SECTORS),
                          backbone="polar", pooling=pooling)
    assert backbone_of(model) == "polar"
    cloud = _cloud(np.random.default_rng(3))
    images = [polar_image(_turn(cloud, k * 2 * np.pi / SECTORS), RINGS, SECTORS, 1.0, 50.0) for k in (0, 1, 5, 18, 29)]
    # train a few steps first so BatchNorm statistics are not the trivial initial ones
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    batch = torch.from_numpy(np.stack([polar_image(_cloud(np.random.default_rng(s)), RINGS, SECTORS, 1.0, 50.0)
                                       for s in range(8)]))
    for _ in range(3):
        optimizer.zero_grad()
        model(batch).pow(2).sum().backward()
        optimizer.step()
    model.eval()
    with torch.no_grad():
        d = model(torch.from_numpy(np.stack(images)))
        near = _cloud(np.random.default_rng(9))
        near = near[np.hypot(near[:, 0], near[:, 1]) < 20.0]  # another place: nothing beyond 20 m
        other = model(torch.from_numpy(polar_image(near, RINGS, SECTORS, 1.0, 50.0)[None]))
    assert torch.allclose(d, d[0].expand_as(d), atol=1e-5)
    assert (d[0] - other[0]).norm() > 1e-2  # another place is another descriptor
    rebuilt = network_from_spec(network_spec(model))
    assert backbone_of(rebuilt) == "polar" and rebuilt.input_shape == model.input_shape
    assert rebuilt.pooling == pooling


def test_roll_fraction_interpolates_between_whole_rolls():
    images = torch.arange(2 * 3 * 4 * 10, dtype=torch.float32).reshape(2, 3, 4, 10)
    whole = roll_fraction(images, torch.tensor([3.0, 9.0]))
    assert torch.equal(whole[0], torch.roll(images[0], 3, dims=-1))
    assert torch.equal(whole[1], torch.roll(images[1], 9, dims=-1))
    half = roll_fraction(images, torch.tensor([2.5, 0.25]))
    expected0 = 0.5 * (torch.roll(images[0], 2, dims=-1) + torch.roll(images[0], 3, dims=-1))
    expected1 = 0.75 * images[1] + 0.25 * torch.roll(images[1], 1, dims=-1)
    assert torch.allclose(half[0], expected0) and torch.allclose(half[1], expected1)


def test_polar_backbone_needs_an_image_shape():
    from schemas.errors import PipelineError

    with pytest.raises(PipelineError, match="polar"):
        build_network("lidar", (8,), 4, 16, input_shape=(64, 3), backbone="polar")
    with pytest.raises(PipelineError, match="backbone"):
        build_network("lidar", (8,), 4, 16, input_shape=(64, 3), backbone="bev")
    with pytest.raises(PipelineError, match="pooling"):
        build_network("lidar", (8,), 4, 16, input_shape=(POLAR_CHANNELS, RINGS, SECTORS), backbone="polar",
                      pooling="max")


def test_shift_polar_moves_the_content_as_a_step_of_the_sensor_would():
    from stages.learning.nets import shift_polar

    rng = np.random.default_rng(4)
    pole = np.c_[rng.normal(12.0, 0.05, 200), rng.normal(3.0, 0.05, 200), rng.uniform(0, 4, 200)]
    image = torch.from_numpy(polar_image(pole, RINGS, SECTORS, 1.0, 50.0))[None]
    for step in ((0.0, 6.0), (6.0, 4.0), (5.0, -9.0)):  # the pole stays far: near the sensor cells are coarse
        moved = pole.copy()
        moved[:, :2] += step
        expected = polar_image(moved, RINGS, SECTORS, 1.0, 50.0)[0]
        got = shift_polar(image, torch.tensor([step], dtype=torch.float32), 1.0, 50.0)[0, 0].numpy()
        ring, sector = np.argwhere(expected > 0)[0]
        hits = np.argwhere(got > 0)
        assert len(hits) >= 1
        sector_gap = np.minimum(np.abs(hits[:, 1] - sector), SECTORS - np.abs(hits[:, 1] - sector))
        assert np.all(np.abs(hits[:, 0] - ring) <= 1) and np.all(sector_gap <= 1), (step, hits, ring, sector)
        assert not np.array_equal(got, image[0, 0].numpy())  # it did move
    unmoved = shift_polar(image, torch.zeros(1, 2), 1.0, 50.0)
    assert torch.equal(unmoved, image)
