"""Local submaps: a frame plus its temporal neighbours within a few metres of travel, in the frame's coordinates.

One 2D laser scan of 180 degrees shares little with the same place seen from another heading; the
neighbourhood the robot swept while passing shares much more (Cartographer matches scans to submaps for
this reason). The neighbours are placed with the temporal registrations (link k maps scan k+1 into scan
k's frame), chained, and the union is voxelised. A failed link ends the chain on that side.

Planar (x, y) arrays and 3x3 SE(2) matrices for 2D laser; 4x4 SE(3) links for 3D LiDAR (build_lidar_submap).
Pure functions of plain values.
"""
from __future__ import annotations

import numpy as np

from stages.geometry.se3 import invert_se3
from stages.io.frames import verification_cloud_of_finite


def se2(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def se2_inv(t: np.ndarray) -> np.ndarray:
    r = t[:2, :2]
    out = np.eye(3)
    out[:2, :2] = r.T
    out[:2, 2] = -r.T @ t[:2, 2]
    return out


def transform_xy(t: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return xy @ t[:2, :2].T + t[:2, 2]


def voxelise_xy(xy: np.ndarray, voxel: float) -> np.ndarray:
    """Mean point of each occupied voxel (2D), in the order of the voxel keys."""
    if len(xy) == 0:
        return np.zeros((0, 2))
    cell = np.floor(xy / voxel).astype(np.int64)
    _, inverse, counts = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    out = np.zeros((len(counts), 2))
    np.add.at(out, inverse, xy)
    return out / counts[:, None]


def chain_links(n: int, src: np.ndarray, relative_poses: np.ndarray, ok: np.ndarray, planar: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    """(links, link_ok) for submap_members from registrations of scan src+1 into scan src (4x4 each):
    (N-1, 3, 3) SE(2) links when planar (x, y, yaw of the 4x4), else (N-1, 4, 4); a link no registration
    gives is the identity, marked failed."""
    size = 3 if planar else 4
    links = np.tile(np.eye(size), (max(n - 1, 0), 1, 1))
    link_ok = np.zeros(max(n - 1, 0), dtype=bool)
    links[src] = relative_poses[:, [0, 1, 3]][:, :, [0, 1, 3]] if planar else relative_poses
    link_ok[src] = ok
    return links, link_ok


def submap_members(i: int, links: np.ndarray, link_ok: np.ndarray, radius: float,
                   max_frames: int) -> list[tuple[int, np.ndarray]]:
    """[(j, T_ij)] of frame i's submap (i itself first): frames reached along the temporal chain within
    `radius` metres of travel and at most `max_frames` steps each way; T_ij maps j's points into i's frame.

    links: (N-1, 3, 3) SE(2) or (N-1, 4, 4) SE(3), link k maps frame k+1 into frame k; link_ok (N-1,) says
    which links hold."""
    n = len(links) + 1
    size = links.shape[-1] if len(links) else 3
    invert = se2_inv if size == 3 else invert_se3
    members = [(i, np.eye(size))]
    for direction in (1, -1):
        t, travel, j = np.eye(size), 0.0, i
        for _ in range(max_frames):
            k = j if direction == 1 else j - 1  # the link between j and its next frame that way
            if not 0 <= k < n - 1 or not link_ok[k]:
                break
            step = links[k] if direction == 1 else invert(links[k])
            travel += float(np.linalg.norm(step[:-1, -1]))
            if travel > radius:
                break
            t = t @ step
            j += direction
            members.append((j, t.copy()))
    return members


def build_submap(i: int, scans_xy: list[np.ndarray], links: np.ndarray, link_ok: np.ndarray, *,
                 radius: float, max_frames: int, voxel: float) -> tuple[np.ndarray, list[int]]:
    """(voxelised (K, 2) points of frame i's submap in i's frame, the frames it holds)."""
    members = submap_members(i, links, link_ok, radius, max_frames)
    pts = np.concatenate([transform_xy(t, scans_xy[j]) for j, t in members]) if members else np.zeros((0, 2))
    return voxelise_xy(pts, voxel), [j for j, _ in members]


def build_lidar_submap(i: int, frame_points, links: np.ndarray, link_ok: np.ndarray, *, radius: float,
                       max_frames: int, voxel: float, normal_radius: float, normal_max_nn: int
                       ) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(points (K, 3), normals (K, 3), frames held) of 3D LiDAR frame i's submap in i's frame: the downsampled
    clouds of its members (frame_points(j) -> (M, 3)) moved by the 4x4 links, voxelised again and given fresh
    normals, as ingest prepares one scan."""
    members = submap_members(i, links, link_ok, radius, max_frames)
    pts = np.concatenate([np.asarray(frame_points(j), np.float64) @ t[:3, :3].T + t[:3, 3] for j, t in members])
    xyz, normals = verification_cloud_of_finite(pts, np.zeros(len(pts)), voxel, np.inf, normal_radius, normal_max_nn)
    return xyz, normals, [j for j, _ in members]


def lidar_submap_chunk(task: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """build_lidar_submap for frames task["first"] .. task["last"] - 1 (an executor task: it carries the
    clouds of those frames and of the neighbours they reach). Returns the points and normals of all of
    them, back to back, each frame's point count and its member count."""
    clouds, settings = task["clouds"], task["settings"]
    built = [build_lidar_submap(i, clouds.__getitem__, task["links"], task["link_ok"], **settings)
             for i in range(task["first"], task["last"])]
    if not built:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    return (np.concatenate([xyz for xyz, _, _ in built]), np.concatenate([nrm for _, nrm, _ in built]),
            np.array([len(xyz) for xyz, _, _ in built], np.int64), np.array([len(m) for _, _, m in built], np.int64))
