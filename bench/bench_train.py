"""Benchmark one training epoch (every frame a query) of both descriptor networks on the CPU.

Inputs are synthetic but structured like a drive: frames along a looping path, neighbours in time look
alike, headings change. Each modality runs in its own child process so its peak RSS is its own.

    python bench/bench_train.py --frames 2000 --epochs 1        # writes bench/results/train.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def path_poses(n_frames: int, rng: np.random.Generator, step: float = 1.0) -> np.ndarray:
    """(N, 3) x, y, heading along a figure-of-eight-like loop driven twice (revisits)."""
    t = np.linspace(0.0, 4.0 * np.pi, n_frames)
    radius = n_frames * step / (8.0 * np.pi)
    x = radius * np.sin(t)
    y = radius * np.sin(t) * np.cos(t)
    heading = np.arctan2(np.gradient(y), np.gradient(x)) + rng.normal(0, 0.05, n_frames)
    return np.stack([x, y, heading], axis=1)


def lidar_frames(n_frames: int, points: int, rng: np.random.Generator, view_radius: float = 25.0) -> np.ndarray:
    """(N, P, 3) float32 clouds: random poles and walls of a world seen from each pose, scaled by 1/radius."""
    poses = path_poses(n_frames, rng)
    lo, hi = poses[:, :2].min(0) - view_radius, poses[:, :2].max(0) + view_radius
    area = float(np.prod(hi - lo))
    world_xy = rng.uniform(lo, hi, size=(int(area * 2), 2))
    world_z = rng.uniform(-1.5, 3.0, size=len(world_xy))
    out = np.empty((n_frames, points, 3), dtype=np.float32)
    for i, (x, y, heading) in enumerate(poses):
        rel = world_xy - (x, y)
        near = np.flatnonzero(np.einsum("ij,ij->i", rel, rel) < view_radius ** 2)
        pick = rng.choice(near, size=points, replace=len(near) < points)
        c, s = math.cos(heading), math.sin(heading)
        local_x = c * rel[pick, 0] + s * rel[pick, 1]
        local_y = -s * rel[pick, 0] + c * rel[pick, 1]
        cloud = np.stack([local_x, local_y, world_z[pick]], axis=1) + rng.normal(0, 0.05, (points, 3))
        out[i] = cloud / view_radius
    return out


def panorama_frames(n_frames: int, height: int, width: int, rng: np.random.Generator, target: Path) -> np.memmap:
    """(N, 3, H, W) float32 memmap: place-dependent mixtures of random smooth textures, rolled by heading."""
    poses = path_poses(n_frames, rng)
    textures = rng.normal(0, 1, size=(24, 3, height // 8, width // 8)).astype(np.float32)
    textures = textures.repeat(8, axis=2).repeat(8, axis=3)  # blocky = low-frequency content
    centres = rng.uniform(poses[:, :2].min(0), poses[:, :2].max(0), size=(len(textures), 2))
    out = np.lib.format.open_memmap(target, mode="w+", dtype=np.float32, shape=(n_frames, 3, height, width))
    for i, (x, y, heading) in enumerate(poses):
        weights = np.exp(-np.sum((centres - (x, y)) ** 2, axis=1) / (2 * 20.0 ** 2))
        image = np.tensordot(weights / (weights.sum() + 1e-6), textures, axes=1)
        image += rng.normal(0, 0.1, image.shape).astype(np.float32)
        out[i] = np.roll(image, int(round(heading * width / (2 * np.pi))), axis=2)
    out.flush()
    return out


def temporal_csr(n_frames: int, window: int, factor: float) -> tuple[np.ndarray, ...]:
    """Positives 0 < |i-j| <= n and non-negatives 0 < |i-j| <= k*n as sorted CSR (the temporal stage's job)."""
    def band(radius: int):
        indptr, indices = [0], []
        for i in range(n_frames):
            row = [j for j in range(max(0, i - radius), min(n_frames, i + radius + 1)) if j != i]
            indices.extend(row)
            indptr.append(len(indices))
        return np.asarray(indptr, np.int64), np.asarray(indices, np.int64)
    return (*band(window), *band(int(window * factor)))


def run_one(modality: str, args: argparse.Namespace) -> dict:
    import torch
    from stages.learning.nets import build_network
    from stages.learning.training import (DEFAULT_MARGIN, DEFAULT_NEGATIVES_PER_QUERY, DEFAULT_POSITIVES_PER_QUERY,
                                 DEFAULT_QUERIES_PER_BATCH, embed, make_optimizer, train_epoch)

    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        backbone = "pointnetvlad"
        if modality == "lidar":
            inputs = lidar_frames(args.frames, args.points, rng)
            widths = (32, 64, 128)
        elif modality == "polar":  # the default LiDAR backbone: polar images (24 x 60) of the same clouds
            from schemas.config import IngestConfig
            from stages.io.polar import polar_image

            cfg = IngestConfig()
            clouds = lidar_frames(args.frames, args.points, rng) * 25.0
            inputs = np.stack([polar_image(c, cfg.polar_rings, cfg.polar_sectors, cfg.min_range, cfg.max_range)
                               for c in clouds])
            widths, backbone, modality = (16, 32, 64, 128), "polar", "lidar"
        else:
            inputs = panorama_frames(args.frames, args.height, args.width, rng, Path(tmp) / "pano.npy")
            widths = (16, 32, 64, 128)
        make_seconds = time.perf_counter() - t0
        csr = temporal_csr(args.frames, window=5, factor=2.0)
        torch.manual_seed(0)
        model = build_network(modality, widths, clusters=16, out_dim=256, input_shape=inputs.shape[1:],
                              backbone=backbone)
        optimizer = make_optimizer(model, lr=1e-4)
        epochs = []
        for epoch in range(args.epochs):
            stats = train_epoch(model, optimizer, inputs, *csr, modality=modality,
                                queries_per_batch=DEFAULT_QUERIES_PER_BATCH,
                                positives_per_query=DEFAULT_POSITIVES_PER_QUERY,
                                negatives_per_query=DEFAULT_NEGATIVES_PER_QUERY, margin=DEFAULT_MARGIN,
                                augment=True, seed=epoch)
            epochs.append({k: round(v, 4) if isinstance(v, float) else v for k, v in stats.items()})
        t0 = time.perf_counter()
        descriptors = embed(model, inputs, batch_size=64)
        embed_seconds = time.perf_counter() - t0
    return {"modality": modality if backbone != "polar" else "lidar (polar)", "frames": args.frames, "input_shape": list(inputs.shape[1:]),
            "parameters": sum(p.numel() for p in model.parameters()), "threads": args.threads,
            "data_seconds": round(make_seconds, 2), "epochs": epochs,
            "seconds_per_epoch": round(float(np.mean([e["seconds"] for e in epochs])), 2),
            "train_frames_per_s": round(float(np.mean([e["frames_per_s"] for e in epochs])), 1),
            "embed_seconds": round(embed_seconds, 2), "embed_frames_per_s": round(args.frames / embed_seconds, 1),
            "descriptor_shape": list(descriptors.shape),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            # other processes on a 2-core box slow torch's threads badly: record the load seen
            "load_avg_1min_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=2000, help="N frames (every frame is a query)")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--modality", choices=["all", "both", "lidar", "polar", "panorama"], default="all",
                        help="lidar = PointNetVLAD, polar = the polar backbone; both = lidar + panorama; all = the three")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--points", type=int, default=1024, help="points per cloud")
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "train.json")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_one(args.modality, args)))
        return
    modalities = {"both": ["lidar", "panorama"], "all": ["polar", "lidar", "panorama"]}.get(args.modality,
                                                                                       [args.modality])
    results = []
    for modality in modalities:  # a fresh process each: its own peak RSS
        cmd = [sys.executable, __file__, "--child", "--modality", modality, "--frames", str(args.frames),
               "--epochs", str(args.epochs), "--threads", str(args.threads), "--points", str(args.points),
               "--height", str(args.height), "--width", str(args.width)]
        done = subprocess.run(cmd, check=True, capture_output=True, text=True)
        result = json.loads(done.stdout.strip().splitlines()[-1])
        results.append(result)
        print(f"{modality:9s} N={result['frames']} input={result['input_shape']} "
              f"params={result['parameters']:,} epoch={result['seconds_per_epoch']} s "
              f"({result['train_frames_per_s']} frames/s, {result['epochs'][-1]['batches']} batches) "
              f"embed={result['embed_seconds']} s peak_rss={result['peak_rss_mb']} MB "
              f"loss first/last={result['epochs'][0]['loss_first_batch']}/{result['epochs'][-1]['loss_last_batch']} "
              f"load={result['load_avg_1min_before_after']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    from bench.common import machine

    args.out.write_text(json.dumps({"machine": machine(), "results": results}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
