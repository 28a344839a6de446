"""Photometric augmentation of panoramas (issue 13 item 3): light and clutter change, geometry does not."""
from __future__ import annotations

import numpy as np
import torch

from stages.learning.nets import RGB_MEAN, RGB_STD
from stages.learning.photometric import augment_light, standardise_per_image


def _images(seed: int = 0, n: int = 6) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(0.1, 0.9, size=(n, 3, 32, 128)).astype(np.float32)
    return (torch.from_numpy(rgb) - torch.tensor(RGB_MEAN).view(1, 3, 1, 1)) / torch.tensor(RGB_STD).view(1, 3, 1, 1)


def _rgb(x: torch.Tensor) -> np.ndarray:
    return (x * torch.tensor(RGB_STD).view(1, 3, 1, 1) + torch.tensor(RGB_MEAN).view(1, 3, 1, 1)).numpy()


def test_strength_zero_is_the_identity_and_a_seed_repeats_itself():
    x = _images()
    assert augment_light(x, np.random.default_rng(0), RGB_MEAN, RGB_STD, 0.0) is x
    a = augment_light(x, np.random.default_rng(5), RGB_MEAN, RGB_STD)
    b = augment_light(x, np.random.default_rng(5), RGB_MEAN, RGB_STD)
    c = augment_light(x, np.random.default_rng(6), RGB_MEAN, RGB_STD)
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_changes_the_light_of_each_image_differently_and_stays_a_valid_image():
    x = _images()
    y = _rgb(augment_light(x, np.random.default_rng(1), RGB_MEAN, RGB_STD))
    assert y.shape == x.shape and y.min() >= -1e-5 and y.max() <= 1 + 1e-5
    ratio = y.reshape(6, 3, -1).mean(axis=2) / _rgb(x).reshape(6, 3, -1).mean(axis=2)
    assert np.ptp(ratio[:, 0]) > 0.2  # exposure differs between images of one batch
    assert np.abs(ratio[:, 0] / ratio[:, 2] - 1).max() > 0.05  # and the colour balance


def test_per_image_standardisation_removes_exposure_and_white_balance():
    x = _images()
    rgb = torch.from_numpy(_rgb(x))
    gained = rgb * torch.tensor([0.6, 0.7, 0.9]).view(1, 3, 1, 1)  # darker, bluer
    norm = lambda t: (t - torch.tensor(RGB_MEAN).view(1, 3, 1, 1)) / torch.tensor(RGB_STD).view(1, 3, 1, 1)
    assert not torch.allclose(norm(rgb), norm(gained), atol=0.1)
    assert torch.allclose(standardise_per_image(norm(rgb)), standardise_per_image(norm(gained)), atol=1e-4)


def test_training_adds_the_light_to_the_roll_of_panoramas():
    from stages.learning.training import _augment

    x = _images()
    def values(t):  # what a roll keeps: each image's values, in any order
        return torch.sort(t.flatten(1), dim=1).values
    rolled = _augment(x, "panorama", np.random.default_rng(0))
    assert not torch.equal(rolled, x) and torch.equal(values(rolled), values(x))
    lit = _augment(x, "panorama", np.random.default_rng(0), light=1.0)
    assert not torch.allclose(values(lit), values(x), atol=1e-3)


def test_the_panorama_network_with_per_image_norm_ignores_exposure_and_white_balance():
    from stages.learning.nets import build_network, network_from_spec, network_spec

    torch.manual_seed(0)
    net = build_network("panorama", (8, 16), 4, 32, input_shape=(3, 32, 128), image_norm="per_image").eval()
    assert network_from_spec(network_spec(net)).image_norm == "per_image"
    x = _images(2)
    rgb = torch.from_numpy(_rgb(x)) * torch.tensor([0.6, 0.7, 0.9]).view(1, 3, 1, 1)
    darker = (rgb - torch.tensor(RGB_MEAN).view(1, 3, 1, 1)) / torch.tensor(RGB_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        assert torch.allclose(net(x), net(darker), atol=1e-4)
        plain = build_network("panorama", (8, 16), 4, 32, input_shape=(3, 32, 128)).eval()
        assert not torch.allclose(plain(x), plain(darker), atol=1e-2)
