"""Train epoch: lazy triplet loss on (query, positives, negatives) from the current label sets.

Resumes from the previous epoch's checkpoint (model + optimizer); embeds every frame with the trained
model at the end so expand, export and evaluate share one embedding per epoch."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from stages.describe import ALIGNED_SPECTRA, SPACE_FILE
from stages.learning.labels import (around_positives, csr_contains, csr_join, csr_minus, load_labels,
                                    pairs_to_csr)

VERSION = 4  # 2: cylinder networks also write their feature maps' azimuth spectra (net.rerank_shortlist);
# 3: train.positives; 4: train.passes and hard negatives
SECTIONS = ("train", "net", "ingest")  # ingest: the polar rings' range, for net.polar_shift_m


def epoch_seed(seed: int, epoch: int) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}:{epoch}".encode()).digest()[:4], "little")


def input_file(modality: str, net: dict) -> str:
    """The ingest file the network reads: polar images for the polar backbone, else net_input.npy."""
    return "polar_input.npy" if modality == "lidar" and net["backbone"] == "polar" else "net_input.npy"


def build_model(modality: str, net: dict, input_shape: tuple[int, ...], bev: dict | None = None):
    from stages.learning.nets import build_network

    if modality == "lidar":
        widths = {"polar": net["polar_widths"], "bev": net["bev_widths"]}.get(net["backbone"], net["point_widths"])
    else:
        widths = net["image_widths"]
    return build_network(modality, tuple(widths), net["clusters"], net["out_dim"], input_shape=input_shape,
                         yaw_orbit=net["yaw_orbit"], backbone=net["backbone"], bev=bev, image_norm=net["image_norm"],
                         pooling=net["pooling"])


def bev_inputs(frames_dir: Path, meta: dict, net: dict) -> tuple[np.ndarray, dict]:
    """The bev backbone's images, rasterised from ingest's verification clouds (kept for ICP anyway, so ingest
    stays as it is for the other backbones), and how (radius; the voxel of 2D laser scans, which ingest derives
    from the data: a new sequence is downsampled with it too)."""
    from stages.io.bev import bev_images_of_ingest

    sensor = meta.get("sensor_settings") or {}
    voxel = sensor.get("voxel") if sensor.get("planar") else None
    return bev_images_of_ingest(frames_dir, net["bev_cells"], net["bev_radius"]), \
        {"radius": net["bev_radius"], "voxel": voxel}


def hard_negative_sets(cfg: dict, sets: dict, decisions, previous: Path | None, n_frames: int):
    """Per frame, the look-alike places to draw hard negatives from (CSR), or None: the nearest frames in the
    previous epoch's descriptors (source "descriptors") or the pairs verification rejected ("rejected"); never
    a frame of the temporal zone, a positive, or a temporal neighbour of a positive."""
    if cfg["hard_negatives"] <= 0 or previous is None:
        return None
    keep_out = csr_join(sets["nonneg"], around_positives(sets["pos"], sets["temporal"]))
    if cfg["hard_negative_source"] == "descriptors":
        from stages.retrieval.neighbours import top_k_pairs

        src, dst = top_k_pairs(np.load(previous / "descriptors.npy"), keep_out, cfg["hard_negative_pool"])
    else:
        rejected = ~decisions.column("accepted").to_numpy(zero_copy_only=False)
        src = decisions.column("src").to_numpy()[rejected].astype(np.int64)
        dst = decisions.column("dst").to_numpy()[rejected].astype(np.int64)
    clear = ~csr_contains(keep_out, src, dst)  # keep_out is symmetric, like the pairs
    return pairs_to_csr(n_frames, src[clear], dst[clear])


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    import torch

    from stages.learning.nets import network_spec
    from stages.learning.training import (embed, embed_with_spectra, load_checkpoint, make_optimizer, save_checkpoint,
                                          train_epoch)

    cfg, net = conf["train"], conf["net"]
    meta = json.loads((inputs["frames"] / "meta.json").read_text())
    modality = meta["modality"]
    bev = None
    if modality == "lidar" and net["backbone"] == "bev":
        data, bev = bev_inputs(inputs["frames"], meta, net)
    else:
        data = np.load(inputs["frames"] / input_file(modality, net), mmap_mode="r")
    sets, decisions = load_labels(inputs["labels"])
    seed = epoch_seed(conf["seed"], env.epoch)
    torch.manual_seed(seed)
    model = build_model(modality, net, tuple(data.shape[1:]), bev).to(env.device)
    optimizer = make_optimizer(model, lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    if "model" in inputs:
        load_checkpoint(inputs["model"] / "checkpoint.pt", model, optimizer)
    stats = train_epoch(model, optimizer, data, *sets["pos"], *sets["nonneg"], modality=modality,
                        queries_per_batch=cfg["queries_per_batch"], positives_per_query=cfg["positives_per_query"],
                        negatives_per_query=cfg["negatives_per_query"], margin=cfg["margin"],
                        augment=cfg["augment"], seed=seed, device=env.device, progress=env.progress,
                        bev_shift=net["bev_shift_m"] / net["bev_radius"] if bev is not None else 0.0,
                        light=cfg["augment_light"],
                        polar_shift=(net["polar_shift_m"], conf["ingest"]["min_range"], conf["ingest"]["max_range"])
                        if modality == "lidar" and net["backbone"] == "polar" else None,
                        preferred=csr_minus(sets["pos"], sets["temporal"]) if cfg["positives"] == "verified_first" else None,
                        hard_negatives=hard_negative_sets(cfg, sets, decisions, inputs.get("model"), len(data)),
                        hard_per_query=cfg["hard_negatives"], passes=cfg["passes"])
    save_checkpoint(out / "checkpoint.pt", model, optimizer, {"epoch": env.epoch, "seed": conf["seed"]})
    (out / "network.json").write_text(json.dumps(network_spec(model), indent=2))
    if net["rerank_shortlist"] > 0 and hasattr(model, "pool"):  # a cylinder network: its maps can be turned
        descriptors, spectra, width = embed_with_spectra(model, data, net["rerank_frequencies"],
                                                         batch_size=cfg["embed_batch"], device=env.device,
                                                         progress=env.progress)
        np.save(out / ALIGNED_SPECTRA, spectra)
        (out / SPACE_FILE).write_text(json.dumps({"variant": "aligned", "shortlist": net["rerank_shortlist"],
                                                  "width": width}, indent=2))
    else:
        descriptors = embed(model, data, batch_size=cfg["embed_batch"], device=env.device, progress=env.progress)
    np.save(out / "descriptors.npy", descriptors.astype(np.float32))
    return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in stats.items()}
