"""Photometric augmentation of panoramas: what changes between two visits of a street besides the heading.

The roll augmentation covers a turned camera; these cover the light and the clutter (issue 13 item 3):
exposure, gamma and colour balance of the whole image, cast shadows (soft-edged darker bands below the
horizon, where the ground and the lower facades are), and occluding blobs (a parked car, a pedestrian: an
ellipse of one colour). Parameters are drawn from the training rng, so a run stays reproducible.
Works on the network input (normalised RGB) and returns it normalised the same way.
"""
from __future__ import annotations

import math

import numpy as np
import torch


def augment_light(images: torch.Tensor, rng: np.random.Generator, mean: np.ndarray, std: np.ndarray,
                  strength: float = 1.0) -> torch.Tensor:
    """(B, 3, H, W) normalised RGB -> the same with a random light and clutter per image."""
    if strength <= 0:
        return images
    b, c, h, w = images.shape
    dev = images.device
    m = torch.as_tensor(np.asarray(mean, np.float32).reshape(1, c, 1, 1), device=dev)
    s = torch.as_tensor(np.asarray(std, np.float32).reshape(1, c, 1, 1), device=dev)
    rgb = (images * s + m).clamp(0.0, 1.0)

    def param(low, high, *shape):
        return torch.as_tensor(rng.uniform(low, high, size=(b, *shape)).astype(np.float32), device=dev)

    k = float(strength)
    gain = torch.exp(param(math.log(0.5) * k, math.log(1.6) * k)).view(b, 1, 1, 1)
    balance = (1.0 + param(-0.15 * k, 0.15 * k, c)).view(b, c, 1, 1)
    gamma = torch.exp(param(math.log(0.7) * k, math.log(1.4) * k)).view(b, 1, 1, 1)
    rgb = (rgb.clamp_min(1e-4) ** gamma * gain * balance).clamp(0.0, 1.0)

    cols = torch.arange(w, device=dev, dtype=torch.float32).view(1, 1, w)
    rows = torch.arange(h, device=dev, dtype=torch.float32).view(1, h, 1)
    # cast shadows: an azimuth band (10-120 deg) below a random row under the horizon, darkened 20-60 %
    centre = param(0, w).view(b, 1, 1)
    half = param(w / 72, w / 6).view(b, 1, 1)
    dist = torch.remainder(cols - centre + w / 2, w) - w / 2  # azimuth wraps
    band = torch.sigmoid((half - dist.abs()) / max(w / 256, 0.5))
    top = param(0.5 * h, 0.8 * h).view(b, 1, 1)
    below = torch.sigmoid((rows - top) / max(h / 64, 0.5))
    on = torch.as_tensor(rng.random(b) < 0.6 * min(k, 1.0), device=dev).view(b, 1, 1)
    shade = 1.0 - param(0.2, 0.6).view(b, 1, 1) * band * below * on
    rgb = rgb * shade.unsqueeze(1)
    # occluding blobs: up to two ellipses (4-15 % of the width across) of one colour, low in the image
    for _ in range(2):
        cx, cy = param(0, w).view(b, 1, 1), param(0.45 * h, 0.9 * h).view(b, 1, 1)
        rx, ry = param(0.02 * w, 0.075 * w).view(b, 1, 1), param(0.05 * h, 0.2 * h).view(b, 1, 1)
        dx = torch.remainder(cols - cx + w / 2, w) - w / 2
        inside = ((dx / rx) ** 2 + ((rows - cy) / ry) ** 2) <= 1.0
        on = torch.as_tensor(rng.random(b) < 0.4 * min(k, 1.0), device=dev).view(b, 1, 1)
        colour = param(0.05, 0.9, c).view(b, c, 1, 1)
        mask = (inside & on).unsqueeze(1)
        rgb = torch.where(mask, colour.expand(b, c, h, w), rgb)
    return (rgb - m) / s


def standardise_per_image(images: torch.Tensor) -> torch.Tensor:
    """Each image's channels to zero mean and unit variance: a gain on the whole image or on one colour
    channel (exposure, white balance) leaves the result unchanged."""
    mean = images.mean(dim=(2, 3), keepdim=True)
    std = images.std(dim=(2, 3), keepdim=True).clamp_min(1e-3)
    return (images - mean) / std
