"""Per-frame preprocessing at ingest: network inputs and verification clouds (pure functions).

Point clouds stay in the sensor frame with the sensor at the origin and are never re-centred, so a
rotation about z is an exact heading change for both the network input and ICP.
"""
from __future__ import annotations

import numpy as np

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)  # RGB
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
PLANAR_Z_TOL = 1e-6  # a scan whose |z| never exceeds this is a 2D laser scan
_VOXEL_PASSES = 5  # at most this many tries of the voxel size that spreads the network input


def finite_xyz(points) -> np.ndarray:
    """The finite points of a cloud as float64 (M, 3); extra columns (intensity) dropped."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (M, 3), got shape {pts.shape}")
    pts = pts[:, :3].astype(np.float64, copy=False)
    return pts[np.isfinite(pts).all(axis=1)]


def _voxel_representatives(pts: np.ndarray, origin: np.ndarray, dims_span: np.ndarray, voxel: float) -> np.ndarray:
    """Index of the first point in each occupied voxel."""
    cell = ((pts - origin) / voxel).astype(np.int64)
    dims = (dims_span / voxel).astype(np.int64) + 1
    keys = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    return np.unique(keys, return_index=True)[1]


def _check_network_args(n_points: int, min_range: float, max_range: float) -> None:
    if n_points < 1:
        raise ValueError("n_points must be >= 1")
    if not 0 <= min_range < max_range:
        raise ValueError("need 0 <= min_range < max_range")


def cloud_network_input(points, n_points: int, min_range: float, max_range: float, seed: int) -> np.ndarray:
    """Exactly n_points points within [min_range, max_range] of the sensor, scaled by 1/max_range.

    More points than needed: one random point per voxel, the voxel size tuned so that about n_points
    voxels are occupied (even spatial coverage instead of the near-range density of a spinning LiDAR);
    then a random choice of n_points voxels, or all voxels topped up with other random points.
    Fewer points than needed: all of them plus random repeats. None: zeros. Deterministic for a seed.
    """
    _check_network_args(n_points, min_range, max_range)  # before the points, as always
    pts = finite_xyz(points)
    return network_input_of_finite(pts, np.linalg.norm(pts, axis=1), n_points, min_range, max_range, seed)


def network_input_of_finite(pts: np.ndarray, r: np.ndarray, n_points: int, min_range: float, max_range: float,
                            seed: int) -> np.ndarray:
    """cloud_network_input of finite float64 (M, 3) points `pts` (as finite_xyz gives them) with their ranges `r`.

    Ingest computes both once per frame and shares them with cloud_for_verification (same numbers)."""
    _check_network_args(n_points, min_range, max_range)
    pts = pts[(r >= min_range) & (r <= max_range)]
    m = len(pts)
    rng = np.random.default_rng(seed)
    if m == 0:
        return np.zeros((n_points, 3), dtype=np.float32)
    if m <= n_points:
        idx = np.concatenate([rng.permutation(m), rng.choice(m, n_points - m, replace=True)])
        return (pts[idx] / max_range).astype(np.float32)

    pts = pts[rng.permutation(m)]  # the first point of each voxel below is then a random one
    origin = pts.min(axis=0)
    span = pts.max(axis=0) - origin
    target = 1.15 * n_points  # a few more voxels than points, so the random choice below has slack
    voxel = float(span.max() or 1.0) / np.sqrt(n_points)
    slope = -1.5  # d log(count) / d log(voxel): -2 for one surface, about -1.5 on real scans; refined below
    last = None
    for _ in range(_VOXEL_PASSES):
        reps = _voxel_representatives(pts, origin, span, voxel)
        count = len(reps)
        if 0.95 * n_points <= count <= 1.4 * n_points:
            break
        if last is not None and last[1] != count and last[0] != voxel:
            slope = float(np.clip(np.log(count / last[1]) / np.log(voxel / last[0]), -3.0, -0.5))
        last = (voxel, count)
        voxel *= float(np.clip((target / count) ** (1.0 / slope), 0.25, 4.0))
    if len(reps) >= n_points:
        chosen = rng.choice(reps, n_points, replace=False)
    else:
        rest = np.setdiff1d(np.arange(m), reps, assume_unique=True)
        chosen = np.concatenate([reps, rng.choice(rest, n_points - len(reps), replace=False)])
    chosen.sort()  # order carries no meaning; sorting keeps it independent of the choice order
    return (pts[chosen] / max_range).astype(np.float32)


def cloud_for_verification(points, voxel: float, max_range: float, normal_radius: float,
                           normal_max_nn: int) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-downsampled xyz within max_range and unit normals facing the sensor, both (K,3) float32.

    3D scans: open3d normals (hybrid radius / max-nn search). 2D scans (all z = 0): normals in the
    plane from PCA of 2D neighbours, so point-to-plane ICP constrains x, y and yaw.
    """
    pts = finite_xyz(points)
    return verification_cloud_of_finite(pts, np.linalg.norm(pts, axis=1), voxel, max_range, normal_radius,
                                        normal_max_nn)


def verification_cloud_of_finite(pts: np.ndarray, r: np.ndarray, voxel: float, max_range: float,
                                 normal_radius: float, normal_max_nn: int) -> tuple[np.ndarray, np.ndarray]:
    """cloud_for_verification of finite float64 points `pts` with their ranges `r` (see network_input_of_finite)."""
    import open3d as o3d

    pts = pts[r <= max_range]
    empty = np.zeros((0, 3), dtype=np.float32)
    if len(pts) == 0:
        return empty, empty.copy()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud = cloud.voxel_down_sample(voxel)
    xyz = np.asarray(cloud.points)
    if np.abs(xyz[:, 2]).max() <= PLANAR_Z_TOL:
        xyz[:, 2] = 0.0
        normals = _planar_normals(xyz[:, :2], normal_radius, normal_max_nn)
    else:
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=normal_max_nn))
        normals = np.asarray(cloud.normals).copy()
        if len(normals) != len(xyz):  # fewer than 3 points: open3d gives none
            normals = _towards_origin(xyz)
        flip = np.einsum("ij,ij->i", normals, xyz) > 0  # face the sensor at the origin
        normals[flip] *= -1
    return xyz.astype(np.float32), normals.astype(np.float32)


def _towards_origin(xyz: np.ndarray) -> np.ndarray:
    """Fallback normal: the unit vector from the point to the sensor (a surface seen face-on)."""
    norm = np.linalg.norm(xyz, axis=1, keepdims=True)
    out = np.zeros_like(xyz)
    ok = norm[:, 0] > 0
    out[ok] = -xyz[ok] / norm[ok]
    out[~ok] = (1.0, 0.0, 0.0) if xyz.shape[1] == 3 else 1.0
    return out


def _planar_normals(xy: np.ndarray, radius: float, max_nn: int) -> np.ndarray:
    """(K,3) in-plane unit normals (z = 0) of a 2D scan, oriented towards the origin."""
    from scipy.spatial import cKDTree

    k = int(min(max(max_nn, 2), len(xy)))
    dist, idx = cKDTree(xy).query(xy, k=k, distance_upper_bound=radius)
    dist, idx = dist.reshape(len(xy), k), idx.reshape(len(xy), k)
    valid = np.isfinite(dist)
    idx = np.where(valid, idx, 0)
    nbr = xy[idx]  # (K, k, 2)
    w = valid[..., None].astype(np.float64)
    count = w.sum(axis=1)  # (K, 1)
    mean = (nbr * w).sum(axis=1) / np.maximum(count, 1)
    d = (nbr - mean[:, None, :]) * w
    cov = np.einsum("kni,knj->kij", d, d)
    # the eigenvector of the smallest eigenvalue of the 2x2 covariance = the line's normal
    _, vecs = np.linalg.eigh(cov)
    normals2 = vecs[:, :, 0]
    fallback = _towards_origin(xy)
    degenerate = (count[:, 0] < 2) | ~np.isfinite(normals2).all(axis=1)
    normals2[degenerate] = fallback[degenerate]
    flip = np.einsum("ij,ij->i", normals2, xy) > 0
    normals2[flip] *= -1
    normals2 /= np.linalg.norm(normals2, axis=1, keepdims=True)
    return np.concatenate([normals2, np.zeros((len(xy), 1))], axis=1)


def _check_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    return img


def panorama_network_input(image, height: int, width: int) -> np.ndarray:
    """(3, height, width) float32, ImageNet-normalised RGB; the last axis is still the azimuth.

    With W a multiple of `width`, rolling the panorama by s*W/width columns rolls the output by s.
    """
    import cv2

    img = _check_image(image)
    small = cv2.resize(img, (int(width), int(height)), interpolation=cv2.INTER_AREA)
    x = (small.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def panorama_gray(image, width: int) -> np.ndarray:
    """(h, width) uint8 grayscale, h = round(H * width / W) so the aspect ratio is kept."""
    import cv2

    img = _check_image(image)
    h0, w0 = img.shape[:2]
    height = max(1, int(round(h0 * width / w0)))
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    interp = cv2.INTER_AREA if width < w0 else cv2.INTER_LINEAR
    return cv2.resize(gray, (int(width), height), interpolation=interp)
