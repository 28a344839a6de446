"""Embed a new sequence with a saved model (RUN/model), preprocessing it exactly as ingest did."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from schemas.errors import DatasetError


def network_input(raw: np.ndarray, index: int, modality: str, p: dict, backbone: str = "pointnetvlad",
                  model=None) -> np.ndarray:
    """One frame as the network reads it; the bev backbone also needs its `model` (how it rasterises)."""
    from stages.io.frames import cloud_network_input, panorama_network_input
    from stages.io.polar import polar_image

    if modality == "lidar" and backbone == "bev":
        from stages.io.bev import bev_image, voxel_cloud

        cloud = voxel_cloud(raw, model.voxel or p["verify_voxel"], p["max_range"])
        return bev_image(cloud, model.input_shape[1], model.radius)
    if modality == "lidar" and backbone == "polar":
        return polar_image(raw, p["polar_rings"], p["polar_sectors"], p["min_range"], p["max_range"])
    if modality == "lidar":
        return cloud_network_input(raw, p["lidar_points"], p["min_range"], p["max_range"], seed=index)
    return panorama_network_input(raw, p["panorama_height"], p["panorama_width"])


def embed_dataset(model_dir: Path, dataset_dir: Path, out: Path, batch: int = 64, topic: str = "") -> tuple[int, int]:
    from stages.learning.nets import backbone_of, load_model
    from stages.io.dataset import load_frame, open_dataset
    from stages.learning.training import embed

    if (Path(model_dir) / "baseline.json").is_file():
        raise DatasetError("this model folder holds a training-free baseline (scancontext / vlad); `embed` needs "
                           "the trained network of a learned variant", where=model_dir)
    model, extra = load_model(model_dir)
    spec = open_dataset(dataset_dir, topic)  # a ROS bag: every message of the topic, no thinning
    if spec.modality != extra["modality"]:
        raise DatasetError(f"the model was trained on {extra['modality']} data, this dataset is {spec.modality}",
                           where=dataset_dir)
    params = extra["ingest"]
    inputs = np.stack([network_input(load_frame(spec, i), i, spec.modality, params, backbone_of(model), model)
                       for i in range(len(spec.frames))]).astype(np.float32)
    descriptors = embed(model, inputs, batch_size=batch).astype(np.float32)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npy")
    np.save(tmp, descriptors)
    tmp.replace(out)
    return descriptors.shape
