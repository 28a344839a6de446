"""The bev backbone: BEV images of scans, the C4 network's exact invariance to quarter turns (approximate in
between), and an end-to-end run of the pipeline with it."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stages.io.bev import BEV_CHANNELS, bev_image
from stages.learning.nets import backbone_of, build_network, network_from_spec, network_spec, turn_images

ROOT = Path(__file__).resolve().parents[1]
CELLS, RADIUS = 32, 40.0


def _cloud(rng: np.random.Generator, n: int = 4000, planar: bool = False, reach: float = 39.0) -> np.ndarray:
    """Points in a disc, clear of cell edges (a quarter turn then moves none across one)."""
    cell = 2 * RADIUS / CELLS
    xy = (rng.integers(0, CELLS, (n, 2)) + rng.uniform(0.1, 0.9, (n, 2))) * cell - RADIUS
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) < reach]
    z = np.zeros(len(xy)) if planar else rng.uniform(-1.7, 6.0, len(xy))
    return np.column_stack([xy, z])


def _turn(points: np.ndarray, angle: float) -> np.ndarray:
    out = points.copy()
    c, s = np.cos(angle), np.sin(angle)
    out[:, 0], out[:, 1] = c * points[:, 0] - s * points[:, 1], s * points[:, 0] + c * points[:, 1]
    return out


def _trained_model(widths=(4, 8, 8)) -> torch.nn.Module:
    """A small bev network after a few steps, so BatchNorm statistics are not the initial ones."""
    torch.manual_seed(0)
    model = build_network("lidar", widths, clusters=4, out_dim=16, input_shape=(BEV_CHANNELS, CELLS, CELLS),
                          backbone="bev", bev={"radius": RADIUS, "voxel": None})
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    batch = torch.from_numpy(np.stack([bev_image(_cloud(np.random.default_rng(s)), CELLS, RADIUS) for s in range(8)]))
    for _ in range(3):
        optimizer.zero_grad()
        model(batch).pow(2).sum().backward()
        optimizer.step()
    return model.eval()


@pytest.mark.parametrize("planar", [False, True])
def test_a_quarter_turn_of_the_sensor_is_a_rot90_of_the_image(planar):
    cloud = _cloud(np.random.default_rng(1), planar=planar)
    image = bev_image(cloud, CELLS, RADIUS)
    assert image.shape == (BEV_CHANNELS, CELLS, CELLS)
    assert image[0].sum() > 0.5 * np.pi / 4 * CELLS ** 2  # the disc is well filled
    assert (image[1].max() > 1.0) != planar  # 3D: heights up to ~7.7 m above the lowest, / 5 m; 2D: none
    found = []
    for k in (1, 2, 3):
        turned = bev_image(_turn(cloud, k * np.pi / 2), CELLS, RADIUS)
        matches = [r for r in range(4) if np.allclose(turned, np.rot90(image, r, axes=(1, 2)), atol=1e-6)]
        assert len(matches) == 1  # exactly one of the four rot90s
        found += matches
    assert sorted(found) == [1, 2, 3]
    # returns beyond the radius do not count; an empty cloud is an empty image
    assert bev_image(np.array([[45.0, 0.0, 0.0]]), CELLS, RADIUS).sum() == 0
    assert np.all(bev_image(np.zeros((0, 3)), CELLS, RADIUS) == 0)


def test_descriptor_is_exactly_invariant_to_quarter_turns_and_nearly_to_others():
    model = _trained_model()
    assert backbone_of(model) == "bev"
    cloud = _cloud(np.random.default_rng(3))
    with torch.no_grad():
        d = model(torch.from_numpy(np.stack([bev_image(_turn(cloud, k * np.pi / 2), CELLS, RADIUS)
                                             for k in range(4)])))
        assert torch.allclose(d, d[0].expand_as(d), atol=1e-5)
        near = _cloud(np.random.default_rng(9), reach=20.0)  # another place: nothing beyond 20 m
        other = model(torch.from_numpy(bev_image(near, CELLS, RADIUS)[None]))[0]
        gap = (d[0] - other).norm()
        assert gap > 1e-2  # another place is another descriptor
        # between quarter turns the image is resampled: closer to itself than to another place
        odd = model(torch.from_numpy(np.stack([bev_image(_turn(cloud, a), CELLS, RADIUS) for a in (0.3, 2.0)])))
        assert ((odd - d[0]).norm(dim=1) < gap).all()
    rebuilt = network_from_spec(network_spec(model))
    assert backbone_of(rebuilt) == "bev" and rebuilt.input_shape == model.input_shape
    assert rebuilt.radius == RADIUS and rebuilt.voxel is None


def test_turn_images_matches_rot90_at_quarter_turns():
    images = torch.rand(2, 3, 8, 8)
    turned = turn_images(images, torch.tensor([np.pi / 2, np.pi], dtype=torch.float32))
    options = [torch.rot90(images[0], r, dims=(1, 2)) for r in range(4)]
    assert any(torch.allclose(turned[0], o, atol=1e-5) for o in options)
    assert torch.allclose(turned[1], torch.rot90(images[1], 2, dims=(1, 2)), atol=1e-5)


def test_turn_images_shift_moves_the_content_after_the_turn():
    images = torch.zeros(2, 1, 8, 8)
    images[:, 0, 4, 4] = 1.0  # row = y, column = x
    half_width = 4  # cells: a shift of 0.25 is one cell
    moved = turn_images(images, torch.tensor([0.0, np.pi / 2], dtype=torch.float32),
                        torch.tensor([[0.25, 0.0], [0.0, -0.5]], dtype=torch.float32))
    assert (moved[0, 0] > 0.5).nonzero().tolist() == [[4, 4 + round(0.25 * half_width)]]
    turned = torch.rot90(images[1, 0], 1)
    turned_at = [tuple(p) for p in (turn_images(images[1:], torch.tensor([np.pi / 2]))[0, 0] > 0.5).nonzero().tolist()]
    assert turned_at in ([tuple(p) for p in (turned > 0.5).nonzero().tolist()],
                         [tuple(p) for p in (torch.rot90(images[1, 0], -1) > 0.5).nonzero().tolist()])
    row, col = turned_at[0]
    assert (moved[1, 0] > 0.5).nonzero().tolist() == [[row - 2, col]]


def test_bev_backbone_checks_its_image_shape():
    from schemas.errors import PipelineError

    with pytest.raises(PipelineError, match="divisible"):
        build_network("lidar", (4, 8, 8, 8), 4, 16, input_shape=(3, 36, 36), backbone="bev")
    with pytest.raises(PipelineError, match="square"):
        build_network("lidar", (4, 8), 4, 16, input_shape=(3, 32, 16), backbone="bev")


def test_bev_backbone_trains_end_to_end_in_a_tiny_run(lidar40, tmp_path):
    run_dir = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    args = ["--epochs", "1", "--set", "net.backbone=bev", "--set", "net.bev_cells=32", "--set",
            "net.bev_widths=[4, 8, 8]", "--set", "train.queries_per_batch=8", "--set", "run.torch_threads=1",
            "--quiet"]
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(lidar40), "--out", str(run_dir), *args],
                            capture_output=True, text=True, cwd=ROOT, env=env, timeout=900)
    assert result.returncode == 0, result.stderr
    spec = json.loads((run_dir / "model" / "network.json").read_text())
    assert spec["backbone"] == "bev" and spec["input_shape"] == [BEV_CHANNELS, 32, 32]
    descriptors = np.load(run_dir / "export" / "descriptors.npy")
    assert descriptors.shape == (40, 256) and np.isfinite(descriptors).all()
    assert np.unique(descriptors.round(4), axis=0).shape[0] > 30  # frames get their own descriptors
    # the saved model embeds a new sequence from raw scans as training saw them (ingest's voxel cloud)
    from stages.learning.embedding import embed_dataset

    out = tmp_path / "again.npy"
    embed_dataset(run_dir / "model", lidar40, out)
    np.testing.assert_allclose(np.load(out), descriptors, atol=1e-4)
