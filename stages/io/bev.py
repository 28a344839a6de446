"""Bird's-eye-view image of a LiDAR or 2D laser scan: a square grid of cells around the sensor (the network
input of the `bev` backbone), rasterised from the voxel-downsampled cloud that ingest keeps for verification.

Cell (row, col) covers y in [-radius + row * c, ...) and x in [-radius + col * c, ...) with c = 2 radius /
cells, so with an even number of cells the grid is symmetric about the sensor and a turn of the sensor by 90
degrees is a torch.rot90 of the image. Only returns within a disc (range < radius) count: a turn by any
angle keeps the same returns inside, which the square's corners would not. Unlike the polar grid,
whose cells grow with range, every cell has the same size, so a sideways step of the sensor (the other lane)
is a shift of the image by the same number of cells everywhere. Channels (BEV_CHANNELS):
  0 occupancy: 1 where the cell holds a return;
  1 height: the highest return above the scan's lowest (1st percentile of z), / 5 m (0 for 2D scans);
  2 density: log(1 + voxels in the cell) / log(1 + 64) (the voxel cloud: a tall structure fills more).
"""
from __future__ import annotations

import numpy as np

BEV_CHANNELS = 3
HEIGHT_SCALE_M = 5.0


def bev_image(points, cells: int, radius: float) -> np.ndarray:
    """(BEV_CHANNELS, cells, cells) float32 image of a cloud (M, >= 3) in the sensor frame."""
    if cells < 2 or cells % 2 or not radius > 0:
        raise ValueError("need an even number of cells >= 2 and radius > 0")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (M, 3), got shape {pts.shape}")
    pts = pts[np.isfinite(pts[:, :3]).all(axis=1)]
    out = np.zeros((BEV_CHANNELS, cells, cells), dtype=np.float32)
    r = np.hypot(pts[:, 0], pts[:, 1])
    pts = pts[r < radius]
    if len(pts) == 0:
        return out
    scale = cells / (2.0 * radius)
    col = np.clip(np.floor((pts[:, 0] + radius) * scale).astype(np.int64), 0, cells - 1)
    row = np.clip(np.floor((pts[:, 1] + radius) * scale).astype(np.int64), 0, cells - 1)
    cell = row * cells + col
    size = cells * cells
    count = np.bincount(cell, minlength=size)
    occupied = count > 0
    out[0].flat[:] = occupied
    z = pts[:, 2] - np.percentile(pts[:, 2], 1.0)
    top = np.full(size, -np.inf)
    np.maximum.at(top, cell, z)
    out[1].flat[:] = np.where(occupied, np.clip(top, 0.0, None) / HEIGHT_SCALE_M, 0.0)
    out[2].flat[:] = np.log1p(count) / np.log1p(64.0)
    return out


def voxel_cloud(points, voxel: float, max_range: float) -> np.ndarray:
    """The cloud as ingest keeps it for verification (finite, range <= max_range, open3d voxel centroids), so
    a new sequence's BEV images (embed, benches) are rasterised from the same points as in training."""
    import open3d as o3d

    from stages.io.frames import finite_xyz

    pts = finite_xyz(points)
    pts = pts[np.linalg.norm(pts, axis=1) <= max_range]
    if len(pts) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(voxel)
    return np.asarray(cloud.points, dtype=np.float32)


def bev_images_of_ingest(frames_dir, cells: int, radius: float) -> np.ndarray:
    """(N, BEV_CHANNELS, cells, cells) float32: the BEV image of every frame's verification cloud in an ingest
    folder (verify_xyz.f32 + verify_offsets.npy)."""
    from pathlib import Path

    frames_dir = Path(frames_dir)
    offsets = np.load(frames_dir / "verify_offsets.npy")
    xyz = np.memmap(frames_dir / "verify_xyz.f32", dtype=np.float32, mode="r").reshape(-1, 3)
    out = np.empty((len(offsets) - 1, BEV_CHANNELS, cells, cells), dtype=np.float32)
    for i in range(len(out)):
        out[i] = bev_image(xyz[offsets[i]:offsets[i + 1]], cells, radius)
    return out
