"""Descriptor networks of TF-VPR: one circular CNN + NetVLAD on cylinder images (panoramas, and the polar
images of LiDAR / 2D laser scans: the default `polar` backbone), a C4 rotation-equivariant CNN + NetVLAD on
bird's-eye-view images of scans (the `bev` backbone), and PointNetVLAD on points (the `pointnetvlad`
backbone); their JSON spec, save/load, and the augmentations (yaw rotation, azimuth roll, image turn).

PointNetVLAD alone is not yaw-invariant, and random-yaw augmentation does not make it so (a frame turned by
180 degrees found itself first in 3 to 10 % of cases): with `yaw_orbit` K > 1 the cloud and its copies turned
by 360/K degree steps are pooled as one point set, which makes the descriptor exactly invariant to those turns.

BatchNorm throughout (as PointNetVLAD): per-sample normalisation (GroupNorm) was measured to learn slower,
since it removes a frame's global feature statistics (e.g. the scale of a room). BatchNorm statistics are
over batch and positions, so they keep point-order invariance and roll equivariance. In eval mode (used
by `embed`) descriptors are per-frame. No dropout: the only randomness of training is the caller's sampling.
"""
from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from schemas.errors import PipelineError
from stages.learning.photometric import standardise_per_image

MODALITIES = ("lidar", "panorama")
POOLINGS = ("netvlad", "fourier")  # of the cylinder networks (polar LiDAR / 2D laser, panoramas)
DEFAULT_LIDAR_POINTS = 1024  # points per cloud fed to PointNetVLAD
DEFAULT_PANORAMA_HW = (64, 256)  # network input size of panoramas (W = azimuth)
SPEC_VERSION = 1
WEIGHTS_FILE = "weights.pt"
SPEC_FILE = "network.json"

# ImageNet statistics: a common, harmless normalisation for RGB input.
RGB_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
RGB_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def default_device() -> str:
    """"cuda" when torch sees a GPU, else "cpu"."""
    return "cuda" if torch.cuda.is_available() else "cpu"


class NetVLAD(nn.Module):
    """Soft-assignment VLAD pooling of K local descriptors (B, C, K) -> (B, clusters * C)."""

    def __init__(self, dim: int, clusters: int):
        super().__init__()
        self.dim = dim
        self.clusters = clusters
        self.assign = nn.Conv1d(dim, clusters, kernel_size=1)
        # Local descriptors are L2-normalised non-negative (after ReLU): start centroids in that orthant.
        self.centroids = nn.Parameter(F.normalize(torch.rand(clusters, dim), dim=1))

    def forward(self, local: torch.Tensor) -> torch.Tensor:
        local = F.normalize(local, dim=1)
        soft = torch.softmax(self.assign(local), dim=1)  # (B, clusters, K)
        # sum_k a_ck (x_k - c_c) = sum_k a_ck x_k - (sum_k a_ck) c_c
        vlad = torch.einsum("bck,bdk->bcd", soft, local) - soft.sum(dim=2, keepdim=True) * self.centroids
        vlad = F.normalize(vlad, dim=2)  # intra-normalisation per cluster
        return F.normalize(vlad.flatten(1), dim=1)


class _DescriptorHead(nn.Module):
    """NetVLAD + linear projection + batch standardisation + final L2 normalisation.

    The lazy triplet loss with the hardest negative has a trivial minimum: shrink every descriptor onto one
    point (loss = margin). A BatchNorm without affine parameters on the projected descriptor keeps each
    dimension at unit variance across the batch, so training cannot collapse and has to discriminate.
    In eval mode it applies the running statistics: embedding stays per-frame."""

    def __init__(self, dim: int, clusters: int, out_dim: int):
        super().__init__()
        self.vlad = NetVLAD(dim, clusters)
        self.project = nn.Linear(clusters * dim, out_dim)
        self.spread = nn.BatchNorm1d(out_dim, affine=False)

    def forward(self, local: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.spread(self.project(self.vlad(local))), dim=1)


class FourierHead(nn.Module):
    """Azimuth-spectrum pooling of a cylinder feature map (B, C, H, W) -> (B, out_dim) unit descriptors: the
    magnitudes of the first `frequencies` terms of the DFT along W, per channel and row, then a linear
    projection, batch standardisation and L2 normalisation (as DiSCO, Xu et al., RA-L 2021, does for polar BEV
    features). |DFT| is invariant to any circular shift along W, so a turn of the sensor changes nothing, yet
    unlike NetVLAD's orderless pooling it keeps how the features are laid out around the sensor, as Scan
    Context's column-aligned comparison does."""

    def __init__(self, dim: int, rows: int, width: int, out_dim: int, frequencies: int = 16):
        super().__init__()
        self.frequencies = max(1, min(int(frequencies), width // 2 + 1))
        self.project = nn.Linear(dim * rows * self.frequencies, out_dim)
        self.spread = nn.BatchNorm1d(out_dim, affine=False)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        spectrum = torch.fft.rfft(features, dim=-1, norm="forward")[..., :self.frequencies].abs()
        spectrum = F.normalize(spectrum.flatten(1), dim=1)
        return F.normalize(self.spread(self.project(spectrum)), dim=1)


class PointNetVLAD(nn.Module):
    """(B, P, 3) float32 points scaled to about [-1, 1] -> (B, out_dim) unit descriptors.

    Shared per-point MLP (1x1 convolutions) then NetVLAD; invariant to the order of the points.
    Works unchanged for 2D laser (z = 0)."""

    modality = "lidar"

    def __init__(self, widths: tuple[int, ...] = (32, 64, 128), clusters: int = 16, out_dim: int = 256,
                 input_shape: tuple[int, ...] | None = None, yaw_orbit: int = 1):
        super().__init__()
        self.yaw_orbit = int(yaw_orbit)
        self.widths = tuple(int(w) for w in widths)
        self.clusters = int(clusters)
        self.out_dim = int(out_dim)
        self.input_shape = tuple(input_shape) if input_shape else (DEFAULT_LIDAR_POINTS, 3)
        layers: list[nn.Module] = []
        channels = 3
        for width in self.widths:
            layers += [nn.Conv1d(channels, width, kernel_size=1), nn.BatchNorm1d(width), nn.ReLU(inplace=True)]
            channels = width
        self.point_mlp = nn.Sequential(*layers)
        self.head = _DescriptorHead(channels, self.clusters, self.out_dim)

    def features(self, points: torch.Tensor) -> torch.Tensor:
        """Per-point features (B, C, P)."""
        return self.point_mlp(points.transpose(1, 2))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if self.yaw_orbit > 1:
            # the cloud and its copies turned by 360/K degree steps pooled as one point set: NetVLAD sums over
            # points, so the descriptor is exactly invariant to those turns (and learns the ones between)
            batch, count, _ = points.shape
            turns = torch.arange(self.yaw_orbit, device=points.device, dtype=points.dtype) * (2 * np.pi / self.yaw_orbit)
            turned = rotate_yaw(points.repeat_interleave(self.yaw_orbit, dim=0), turns.repeat(batch))
            local = self.features(turned)  # (B * K, C, P)
            local = local.reshape(batch, self.yaw_orbit, -1, count).transpose(1, 2).reshape(batch, -1, self.yaw_orbit * count)
            return self.head(local)
        return self.head(self.features(points))


class CircularConv2d(nn.Module):
    """3x3-style convolution padded circularly along W (azimuth wraps) and with zeros along H."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int | tuple = 1):
        super().__init__()
        self.pad = kernel_size // 2
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.pad(x, (self.pad, self.pad, 0, 0), mode="circular")
        x = F.pad(x, (0, 0, self.pad, self.pad))
        return self.conv(x)


class CylinderNetVLAD(nn.Module):
    """(B, C, H, W) image on a cylinder (W = azimuth, wrapping) -> (B, out_dim) unit descriptors: the network
    of panoramas (C = 3, normalised RGB) and of LiDAR / 2D laser polar images (C channels, rings x sectors).

    Per width: a stride-2 and a stride-1 circular convolution; `azimuth_stride` is the stride of the first one
    along W (2 for panoramas; 1 for polar images, which keep every sector). The feature map is exactly
    equivariant to a circular shift of the columns by a multiple of azimuth_stride ** len(widths) when W is
    divisible by it, and NetVLAD pools all positions in any order, so the descriptor is exactly invariant to
    such a shift: with azimuth_stride 1, to a turn of the sensor by any whole number of sectors."""

    def __init__(self, widths: tuple[int, ...] = (16, 32, 64, 128), clusters: int = 16, out_dim: int = 256,
                 input_shape: tuple[int, ...] | None = None, azimuth_stride: int = 2, modality: str = "panorama",
                 image_norm: str = "dataset", pooling: str = "netvlad"):
        super().__init__()
        if pooling not in POOLINGS:
            raise PipelineError(f"unknown pooling {pooling!r}; expected one of {POOLINGS}", where="net.pooling")
        self.modality = modality
        self.pooling = pooling
        self.image_norm = image_norm
        self.widths = tuple(int(w) for w in widths)
        self.clusters = int(clusters)
        self.out_dim = int(out_dim)
        self.input_shape = tuple(input_shape) if input_shape else (3, *DEFAULT_PANORAMA_HW)
        self.azimuth_stride = int(azimuth_stride)
        self.stride = self.azimuth_stride ** len(self.widths)
        layers: list[nn.Module] = []
        channels = int(self.input_shape[0])
        for width in self.widths:
            layers += [CircularConv2d(channels, width, stride=(2, self.azimuth_stride)), nn.BatchNorm2d(width),
                       nn.ReLU(inplace=True),
                       CircularConv2d(width, width, stride=1), nn.BatchNorm2d(width), nn.ReLU(inplace=True)]
            channels = width
        self.cnn = nn.Sequential(*layers)
        if pooling == "fourier":
            rows, width = self.input_shape[1], self.input_shape[2]
            for _ in self.widths:  # the map's size after each stride-2 (rows) / azimuth_stride (columns) layer
                rows, width = (rows - 1) // 2 + 1, (width - 1) // self.azimuth_stride + 1
            self.head = FourierHead(channels, rows, width, self.out_dim)
        else:
            self.head = _DescriptorHead(channels, self.clusters, self.out_dim)

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """CNN feature map (B, C, H / stride, W / stride) before pooling."""
        if self.image_norm == "per_image":  # exposure and white balance of the whole image removed
            images = standardise_per_image(images)
        return self.cnn(images)

    def pool(self, features: torch.Tensor) -> torch.Tensor:
        """The feature map (from `features`) -> the unit descriptor."""
        return self.head(features if self.pooling == "fourier" else features.flatten(2))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.pool(self.features(images))


def PanoramaNetVLAD(widths: tuple[int, ...] = (16, 32, 64, 128), clusters: int = 16, out_dim: int = 256,
                    input_shape: tuple[int, ...] | None = None, image_norm: str = "dataset",
                    pooling: str = "netvlad") -> CylinderNetVLAD:
    """The panorama network: CylinderNetVLAD on (3, H, W) RGB, stride 2 along the azimuth."""
    return CylinderNetVLAD(widths, clusters, out_dim, input_shape, azimuth_stride=2, modality="panorama",
                           image_norm=image_norm, pooling=pooling)


class LiftC4(nn.Module):
    """Lifting convolution of the rotation group C4: (B, Cin, H, W) -> (B, Cout, 4, H, W), orientation r holding
    the response to the filter turned by r quarter turns. Turning the input by 90 degrees turns every map
    and shifts the orientation axis by one (zero padding and odd kernels keep this exact)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        nn.init.kaiming_uniform_(self.weight, a=5 ** 0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.weight.shape[0]
        weight = torch.cat([torch.rot90(self.weight, r, dims=(2, 3)) for r in range(4)])  # (4 Cout, Cin, k, k)
        y = F.conv2d(x, weight, padding=self.weight.shape[-1] // 2)
        return y.unflatten(1, (4, out)).transpose(1, 2) + self.bias[None, :, None, None, None]


class GroupConvC4(nn.Module):
    """Group convolution on C4 feature maps (B, Cin, 4, H, W) -> (B, Cout, 4, H, W): for output orientation r
    the filter is turned by r quarter turns and its input-orientation axis shifted by r, which keeps the
    equivariance of LiftC4 through the layers. One conv2d over the orientations stacked as channels."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, 4, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        nn.init.kaiming_uniform_(self.weight, a=5 ** 0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, cin, _, k, _ = self.weight.shape
        weight = torch.cat([torch.rot90(torch.roll(self.weight, r, dims=2), r, dims=(3, 4)) for r in range(4)])
        y = F.conv2d(x.flatten(1, 2), weight.reshape(4 * out, cin * 4, k, k), padding=k // 2)
        return y.unflatten(1, (4, out)).transpose(1, 2) + self.bias[None, :, None, None, None]


class BEVNetVLAD(nn.Module):
    """(B, C, cells, cells) bird's-eye-view images of scans -> (B, out_dim) unit descriptors (BEVPlace++ / REIN
    style: a rotation-equivariant CNN, then NetVLAD).

    Per width: a C4 convolution (the first lifts the image to the group), BatchNorm shared by the four
    orientations, ReLU, and a 2x2 max-pool between widths (a stride-2 convolution would sample a grid that a
    quarter turn does not map onto itself). The last map is max-pooled over the orientations, which makes it
    turn with the image but not change its values, and NetVLAD pools its positions in any order: the
    descriptor is exactly invariant to a turn by 90 degrees (cells divisible by 2 ** (len(widths) - 1)) and,
    being orderless over positions, changes little when the scene shifts by a few cells (a lateral offset).
    Yaw augmentation (turn_images) teaches the turns in between. `radius` and `voxel` say how the images
    were rasterised (stages/io/bev.py), so a new sequence gets the same input."""

    modality = "lidar"

    def __init__(self, widths: tuple[int, ...] = (8, 16, 32, 64), clusters: int = 16, out_dim: int = 256,
                 input_shape: tuple[int, ...] | None = None, radius: float = 40.0, voxel: float | None = None):
        super().__init__()
        self.widths = tuple(int(w) for w in widths)
        self.clusters = int(clusters)
        self.out_dim = int(out_dim)
        self.input_shape = tuple(input_shape) if input_shape else (3, 64, 64)
        self.radius = float(radius)
        self.voxel = None if voxel is None else float(voxel)
        cells = int(self.input_shape[1])
        if self.input_shape[1] != self.input_shape[2] or cells % (2 ** (len(self.widths) - 1)):
            raise PipelineError(f"the bev backbone needs square images whose side is divisible by "
                                f"{2 ** (len(self.widths) - 1)}, got {self.input_shape}", where="net.bev_cells")
        layers: list[nn.Module] = []
        channels = int(self.input_shape[0])
        for k, width in enumerate(self.widths):
            if k:
                layers.append(nn.MaxPool3d((1, 2, 2)))
            layers += [LiftC4(channels, width) if k == 0 else GroupConvC4(channels, width),
                       nn.BatchNorm3d(width), nn.ReLU(inplace=True)]
            channels = width
        self.cnn = nn.Sequential(*layers)
        self.head = _DescriptorHead(channels, self.clusters, self.out_dim)

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """Orientation-pooled feature map (B, C, H', W') before NetVLAD."""
        return self.cnn(images).amax(dim=2)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(images).flatten(2))


BACKBONES = ("polar", "bev", "pointnetvlad")  # LiDAR / 2D laser; panoramas always use the cylinder network


def backbone_of(model: nn.Module) -> str:
    if isinstance(model, PointNetVLAD):
        return "pointnetvlad"
    if isinstance(model, BEVNetVLAD):
        return "bev"
    return "polar" if model.modality == "lidar" else "cylinder"


def build_network(modality: str, widths: tuple[int, ...], clusters: int, out_dim: int,
                  input_shape: tuple[int, ...] | None = None, yaw_orbit: int = 1,
                  backbone: str = "pointnetvlad", bev: dict | None = None, image_norm: str = "dataset",
                  pooling: str = "netvlad") -> nn.Module:
    """A fresh network; its initial weights come from torch's global seed (torch.manual_seed before).
    LiDAR: backbone "pointnetvlad" on (P, 3) points, "polar" on (C, rings, sectors) polar images or "bev" on
    (C, cells, cells) bird's-eye-view images (`bev`: their radius and voxel, see BEVNetVLAD)."""
    if modality not in MODALITIES:
        raise PipelineError(f"unknown modality {modality!r}; expected one of {MODALITIES}", where="modality")
    if not widths or any(int(w) < 1 for w in widths) or int(clusters) < 1 or int(out_dim) < 1:
        raise PipelineError(f"invalid network sizes widths={tuple(widths)} clusters={clusters} out_dim={out_dim}",
                            where="net")
    if modality == "lidar" and backbone == "pointnetvlad":
        return PointNetVLAD(tuple(widths), clusters, out_dim, input_shape, yaw_orbit=yaw_orbit)
    if modality == "lidar" and backbone == "polar":
        if not input_shape or len(input_shape) != 3:
            raise PipelineError(f"the polar backbone needs input_shape (C, rings, sectors), got {input_shape}",
                                where="net.backbone")
        return CylinderNetVLAD(tuple(widths), clusters, out_dim, input_shape, azimuth_stride=1, modality="lidar",
                               pooling=pooling)
    if modality == "lidar" and backbone == "bev":
        if not input_shape or len(input_shape) != 3:
            raise PipelineError(f"the bev backbone needs input_shape (C, cells, cells), got {input_shape}",
                                where="net.backbone")
        return BEVNetVLAD(tuple(widths), clusters, out_dim, input_shape, **(bev or {}))
    if modality == "lidar":
        raise PipelineError(f"unknown backbone {backbone!r}; expected one of {BACKBONES}", where="net.backbone")
    return PanoramaNetVLAD(tuple(widths), clusters, out_dim, input_shape, image_norm=image_norm, pooling=pooling)


def network_spec(model: nn.Module) -> dict[str, Any]:
    """JSON-able description from which `network_from_spec` rebuilds the same architecture."""
    spec = {"spec_version": SPEC_VERSION, "modality": model.modality, "widths": list(model.widths),
            "clusters": model.clusters, "out_dim": model.out_dim, "input_shape": list(model.input_shape)}
    if getattr(model, "yaw_orbit", 1) > 1:
        spec["yaw_orbit"] = model.yaw_orbit
    if backbone_of(model) == "polar":
        spec["backbone"] = "polar"
    if backbone_of(model) == "bev":
        spec.update(backbone="bev", bev={"radius": model.radius, "voxel": model.voxel})
    if getattr(model, "image_norm", "dataset") != "dataset":
        spec["image_norm"] = model.image_norm
    if getattr(model, "pooling", "netvlad") != "netvlad":
        spec["pooling"] = model.pooling
    return spec


def network_from_spec(spec: dict[str, Any]) -> nn.Module:
    try:
        return build_network(spec["modality"], tuple(int(w) for w in spec["widths"]), int(spec["clusters"]),
                             int(spec["out_dim"]), tuple(int(s) for s in spec.get("input_shape") or ()) or None,
                             yaw_orbit=int(spec.get("yaw_orbit", 1)), backbone=spec.get("backbone", "pointnetvlad"),
                             bev=spec.get("bev"), image_norm=spec.get("image_norm", "dataset"),
                             pooling=spec.get("pooling", "netvlad"))
    except (KeyError, TypeError, ValueError) as exc:
        raise PipelineError(f"invalid network spec ({type(exc).__name__}: {exc})", where=SPEC_FILE) from exc


def atomic_write_bytes(path: Path, write) -> None:
    """Write through a temp file in the same directory, fsync, rename: readers never see half a file."""
    from stages.io.atomic import atomic_write

    # Serialise in memory first: torch.save on a full disk fails with a RuntimeError from its zip writer
    # ("unexpected pos ..."), a plain write gives the OSError (ENOSPC) that names the file.
    buffer = io.BytesIO()
    write(buffer)
    atomic_write(Path(path), lambda tmp: tmp.write_bytes(buffer.getbuffer()))


def save_model(dir: Path, model: nn.Module, extra: dict[str, Any] | None = None) -> Path:
    """Write `dir/weights.pt` (state_dict on the CPU) and `dir/network.json` (spec + extra); returns dir."""
    dir = Path(dir)
    state = {name: tensor.detach().cpu() for name, tensor in model.state_dict().items()}
    spec = network_spec(model)
    spec["extra"] = extra or {}
    text = json.dumps(spec, indent=2, sort_keys=True).encode()
    atomic_write_bytes(dir / WEIGHTS_FILE, lambda handle: torch.save(state, handle))
    atomic_write_bytes(dir / SPEC_FILE, lambda handle: handle.write(text))  # spec last: marks completeness
    return dir


def load_state(path: Path, map_location: str = "cpu") -> Any:
    """torch.load(weights_only=True) with a PipelineError naming the file when it is missing or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise PipelineError("file not found", where=path)
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many kinds (pickle, zip, EOF, runtime) for a damaged file
        raise PipelineError(f"cannot read torch file ({type(exc).__name__}: {exc})", where=path) from exc


def load_into(model: nn.Module, state: Any, where: Path) -> None:
    """load_state_dict with a PipelineError when the weights do not fit the architecture."""
    try:
        model.load_state_dict(state)
    except Exception as exc:
        raise PipelineError(f"weights do not match the network ({type(exc).__name__}: {exc})", where=where) from exc


def load_model(dir: Path) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the network saved by `save_model` (on the CPU) and return it with its `extra` dict."""
    dir = Path(dir)
    spec_path = dir / SPEC_FILE
    if not spec_path.is_file():
        raise PipelineError("no saved model here (network.json missing)", where=spec_path)
    try:
        spec = json.loads(spec_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PipelineError(f"cannot read network spec ({exc})", where=spec_path) from exc
    if not isinstance(spec, dict):
        raise PipelineError("network spec is not a JSON object", where=spec_path)
    model = network_from_spec(spec)
    load_into(model, load_state(dir / WEIGHTS_FILE), dir / WEIGHTS_FILE)
    return model, dict(spec.get("extra") or {})


def rotate_yaw(points: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotate each cloud (B, P, 3) about z by its angle yaw (B,) radians (counter-clockwise seen from above)."""
    cos, sin = torch.cos(yaw).to(points.dtype), torch.sin(yaw).to(points.dtype)
    x, y = points[..., 0], points[..., 1]
    rotated_x = cos[:, None] * x - sin[:, None] * y
    rotated_y = sin[:, None] * x + cos[:, None] * y
    return torch.stack((rotated_x, rotated_y, points[..., 2]), dim=-1)


def roll_azimuth(images: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Per-sample torch.roll along W: out[b, :, :, (u + shift[b]) % W] = images[b, :, :, u]."""
    width = images.shape[-1]
    source = (torch.arange(width, device=images.device)[None, :] - shift.to(images.device).long()[:, None]) % width
    index = source[:, None, None, :].expand(images.shape)
    return torch.gather(images, -1, index)


def roll_fraction(images: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Turn polar images (B, C, H, W) by `shift` (B,) columns, fractions included: a whole-column circular
    roll, then linear interpolation between neighbouring columns for the fraction."""
    whole = torch.floor(shift)
    frac = (shift - whole).to(images.dtype)[:, None, None, None]
    base = roll_azimuth(images, whole.long())
    return base * (1 - frac) + roll_azimuth(base, torch.ones_like(whole).long()) * frac


def shift_polar(images: torch.Tensor, shift: torch.Tensor, min_range: float, max_range: float) -> torch.Tensor:
    """Move the content of polar images (B, C, rings, sectors) by `shift` (B, 2) metres along the sensor's
    (x, y): the sensor stood that far the other way (without the occlusions a real step changes). Each cell
    takes the nearest cell of where its centre came from; what came from outside the rings is empty."""
    batch, _, rings, sectors = images.shape
    width = (max_range - min_range) / rings
    device, dtype = images.device, images.dtype
    radius = min_range + (torch.arange(rings, device=device, dtype=dtype) + 0.5) * width
    azimuth = (torch.arange(sectors, device=device, dtype=dtype) + 0.5) * (2 * np.pi / sectors)
    x = radius[:, None] * torch.cos(azimuth)[None, :] - shift[:, 0, None, None].to(dtype)
    y = radius[:, None] * torch.sin(azimuth)[None, :] - shift[:, 1, None, None].to(dtype)
    ring = (torch.hypot(x, y) - min_range) / width - 0.5  # cell-centre coordinates of the source
    sector = torch.remainder(torch.atan2(y, x) * (sectors / (2 * np.pi)) - 0.5, sectors)
    padded = torch.cat([images[..., -1:], images, images[..., :1]], dim=-1)  # the azimuth wraps
    grid = torch.stack([(sector + 1) / (sectors + 1) * 2 - 1, ring / max(rings - 1, 1) * 2 - 1], dim=-1)
    return F.grid_sample(padded, grid, mode="nearest", padding_mode="zeros", align_corners=True)


def turn_images(images: torch.Tensor, angle: torch.Tensor, shift: torch.Tensor | None = None) -> torch.Tensor:
    """Turn square images (B, C, H, W) about their centre by `angle` (B,) radians, bilinearly, zeros outside:
    a BEV image of the sensor turned by that angle (up to resampling); `shift` (B, 2) then moves the content
    by that fraction of the half-width along (x, y): the sensor moved sideways (without the other occlusions
    a real step gives)."""
    cos, sin = torch.cos(angle).to(images.dtype), torch.sin(angle).to(images.dtype)
    dx, dy = (torch.zeros_like(cos), torch.zeros_like(cos)) if shift is None else shift.to(images.dtype).unbind(1)
    # affine_grid maps output to input coordinates (A p + t): content moves by +shift with t = -A shift
    tx, ty = -(cos * dx - sin * dy), -(sin * dx + cos * dy)
    theta = torch.stack([torch.stack([cos, -sin, tx], 1), torch.stack([sin, cos, ty], 1)], 1)
    grid = F.affine_grid(theta, list(images.shape), align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def panorama_to_input(images: np.ndarray) -> np.ndarray:
    """uint8 RGB panoramas (N, H, W, 3) or (H, W, 3) -> normalised float32 (N, 3, H, W) network input.

    Resizing to the network input size is the caller's job (ingest)."""
    batch = np.asarray(images)
    if batch.ndim == 3:
        batch = batch[None]
    if batch.ndim != 4 or batch.shape[-1] != 3:
        raise PipelineError(f"expected RGB panoramas (N, H, W, 3), got shape {batch.shape}", where="panorama")
    scaled = (batch.astype(np.float32) / 255.0 - RGB_MEAN) / RGB_STD
    return np.ascontiguousarray(scaled.transpose(0, 3, 1, 2))
