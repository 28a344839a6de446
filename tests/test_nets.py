"""Descriptor networks: shapes, invariances, augmentations, spec and save/load."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from schemas.errors import PipelineError
from stages.learning.nets import (PanoramaNetVLAD, PointNetVLAD, build_network, load_model, network_from_spec,
                         network_spec, panorama_to_input, roll_azimuth, rotate_yaw, save_model)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def small_lidar(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_network("lidar", (8, 16), clusters=4, out_dim=16, input_shape=(64, 3))


def small_panorama(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_network("panorama", (8, 16), clusters=4, out_dim=16, input_shape=(3, 16, 64))


def test_rotate_yaw_equals_rotation_matrix():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(3, 20, 3)).astype(np.float32)
    yaw = np.array([0.0, 0.7, -2.5], dtype=np.float32)
    rotated = rotate_yaw(torch.from_numpy(points), torch.from_numpy(yaw)).numpy()
    for b in range(3):
        c, s = math.cos(yaw[b]), math.sin(yaw[b])
        matrix = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        np.testing.assert_allclose(rotated[b], points[b] @ matrix.T, atol=1e-5)
    # +90 deg about z turns forward (+x) into left (+y); a 2D scan stays planar
    turned = rotate_yaw(torch.tensor([[[1.0, 0.0, 0.0]]]), torch.tensor([math.pi / 2])).numpy()
    np.testing.assert_allclose(turned, [[[0.0, 1.0, 0.0]]], atol=1e-6)


def test_roll_azimuth_equals_np_roll():
    rng = np.random.default_rng(2)
    images = rng.normal(size=(4, 3, 5, 12)).astype(np.float32)
    shifts = np.array([0, 3, -5, 13])
    rolled = roll_azimuth(torch.from_numpy(images), torch.from_numpy(shifts)).numpy()
    for b in range(4):
        np.testing.assert_array_equal(rolled[b], np.roll(images[b], shifts[b], axis=2))


def test_networks_output_unit_descriptors():
    clouds = torch.randn(5, 64, 3) * 0.5
    clouds[1:3, :, 2] = 0.0  # 2D laser frames are just clouds with z = 0
    for model, batch in ((small_lidar(), clouds), (small_panorama(), torch.randn(5, 3, 16, 64))):
        model.eval()
        with torch.no_grad():
            out = model(batch)
        assert out.shape == (5, 16) and out.dtype == torch.float32
        np.testing.assert_allclose(out.norm(dim=1).numpy(), 1.0, atol=1e-5)
        assert torch.isfinite(out).all()


def test_panorama_feature_map_is_exactly_roll_equivariant():
    model = small_panorama()  # stride 4: input width 64 -> feature width 16
    assert model.stride == 4
    images = torch.randn(2, 3, 16, 64)
    with torch.no_grad():
        base = model.features(images)
        for steps in (1, 5, -3):
            rolled = model.features(torch.roll(images, steps * model.stride, dims=3))
            torch.testing.assert_close(rolled, torch.roll(base, steps, dims=3), atol=1e-5, rtol=1e-5)
        # zero padding along the height: no such symmetry vertically
        assert not torch.allclose(model.features(torch.roll(images, 4, dims=2)), torch.roll(base, 1, dims=2),
                                  atol=1e-3)
    model.eval()
    with torch.no_grad():  # pooling all positions: the descriptor ignores a stride-multiple heading change
        torch.testing.assert_close(model(torch.roll(images, 8, dims=3)), model(images), atol=1e-5, rtol=1e-5)


def test_pointnetvlad_ignores_point_order():
    model = small_lidar().eval()
    clouds = torch.randn(3, 64, 3)
    order = torch.randperm(64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        torch.testing.assert_close(model(clouds[:, order]), model(clouds), atol=1e-5, rtol=1e-5)


def test_yaw_orbit_makes_the_descriptor_invariant_to_its_turns(tmp_path):
    torch.manual_seed(0)
    model = build_network("lidar", (8, 16), clusters=4, out_dim=16, input_shape=(64, 3), yaw_orbit=4)
    with torch.no_grad():
        model.train()(torch.randn(6, 64, 3))  # running statistics away from their initial values
    model.eval()
    clouds = torch.randn(3, 64, 3)
    with torch.no_grad():
        plain = model(clouds)
        for k in (1, 2, 3):  # exact for multiples of 90 degrees
            turned = model(rotate_yaw(clouds, torch.full((3,), k * math.pi / 2)))
            torch.testing.assert_close(turned, plain, atol=1e-5, rtol=1e-5)
        assert (model(rotate_yaw(clouds, torch.full((3,), 0.3))) - plain).abs().max() > 1e-3  # not in between
    assert network_spec(model)["yaw_orbit"] == 4 and "yaw_orbit" not in network_spec(small_lidar())
    save_model(tmp_path / "m", model)
    loaded, _ = load_model(tmp_path / "m")
    with torch.no_grad():
        torch.testing.assert_close(loaded.eval()(clouds), plain, atol=0, rtol=0)


def test_build_network_is_deterministic_from_torch_seed():
    first, again, other = small_lidar(7).state_dict(), small_lidar(7).state_dict(), small_lidar(8).state_dict()
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert not all(torch.equal(first[k], other[k]) for k in first)


def test_build_network_rejects_bad_arguments():
    with pytest.raises(PipelineError, match="modality"):
        build_network("sonar", (8,), 4, 16)
    with pytest.raises(PipelineError):
        build_network("lidar", (), 4, 16)


def test_spec_is_json_and_rebuilds_the_architecture():
    for model in (small_lidar(), small_panorama()):
        spec = json.loads(json.dumps(network_spec(model)))
        rebuilt = network_from_spec(spec)
        assert type(rebuilt) is type(model) and network_spec(rebuilt) == spec
        assert {k: v.shape for k, v in rebuilt.state_dict().items()} == {
            k: v.shape for k, v in model.state_dict().items()}
    assert network_spec(small_panorama())["input_shape"] == [3, 16, 64]
    with pytest.raises(PipelineError):
        network_from_spec({"modality": "lidar"})


def test_default_sizes():
    lidar, pano = PointNetVLAD(), PanoramaNetVLAD()
    assert lidar.input_shape == (1024, 3) and pano.input_shape == (3, 64, 256)
    assert lidar.out_dim == pano.out_dim == 256


def test_save_load_round_trip(tmp_path):
    model = small_panorama()
    with torch.no_grad():  # move the BatchNorm running statistics away from their initial values
        model.train()(torch.randn(6, 3, 16, 64))
    save_model(tmp_path / "model", model, {"epoch": 3, "variant": "tfvpr"})
    assert (tmp_path / "model" / "weights.pt").is_file() and (tmp_path / "model" / "network.json").is_file()
    loaded, extra = load_model(tmp_path / "model")
    assert extra == {"epoch": 3, "variant": "tfvpr"}
    images = torch.randn(3, 3, 16, 64)
    model.eval(), loaded.eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded(images), model(images), atol=0, rtol=0)


def test_load_model_missing_or_corrupt_raises_pipeline_error(tmp_path):
    with pytest.raises(PipelineError) as missing:
        load_model(tmp_path / "nothing")
    assert "nothing" in missing.value.where
    save_model(tmp_path / "m", small_lidar(), {})
    weights = tmp_path / "m" / "weights.pt"
    weights.write_bytes(weights.read_bytes()[:100])  # truncated download / crash mid-copy
    with pytest.raises(PipelineError) as corrupt:
        load_model(tmp_path / "m")
    assert corrupt.value.where == str(weights)
    (tmp_path / "m" / "network.json").write_text("{not json")
    with pytest.raises(PipelineError):
        load_model(tmp_path / "m")


def test_load_model_rejects_weights_of_another_architecture(tmp_path):
    save_model(tmp_path / "m", small_lidar(), {})
    spec_path = tmp_path / "m" / "network.json"
    spec = json.loads(spec_path.read_text())
    spec["widths"] = [8, 32]
    spec_path.write_text(json.dumps(spec))
    with pytest.raises(PipelineError, match="do not match"):
        load_model(tmp_path / "m")


def test_panorama_to_input_layout_and_errors():
    image = np.zeros((16, 64, 3), dtype=np.uint8)
    image[:, 10] = 255
    batch = panorama_to_input(image)
    assert batch.shape == (1, 3, 16, 64) and batch.dtype == np.float32
    assert batch[0, 0, 0, 10] > batch[0, 0, 0, 11]
    with pytest.raises(PipelineError):
        panorama_to_input(np.zeros((16, 64), dtype=np.uint8))


def test_real_kitti_scan_descriptor_is_order_and_planarity_safe():
    scan_path = DATA / "kitti00_scans" / "000000.bin"
    if not scan_path.is_file():
        pytest.skip(f"real data not present at {scan_path}")
    scan = np.fromfile(scan_path, dtype=np.float32).reshape(-1, 4)[:, :3]
    ranges = np.linalg.norm(scan[:, :2], axis=1)
    scan = scan[(ranges > 1.0) & (ranges < 50.0)]
    rng = np.random.default_rng(0)
    cloud = scan[rng.choice(len(scan), 1024, replace=False)] / 50.0
    torch.manual_seed(0)
    model = build_network("lidar", (32, 64, 128), 16, 256).eval()
    clouds = torch.from_numpy(np.stack([cloud, cloud[rng.permutation(1024)], cloud * [1, 1, 0]]).astype(np.float32))
    with torch.no_grad():
        out = model(clouds)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[1], out[0], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out[2], out[0], atol=1e-4)  # flattening to 2D is a different input
