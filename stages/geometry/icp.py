"""Geometric verification of LiDAR pairs: yaw-seeded, coarse-to-fine point-to-plane ICP (open3d).

Revisits come from any heading, so ICP is started from several yaw seeds (from Scan Context, see
yaw_seeds_from_scan_context), never from the identity alone. Flat 2D laser scans (all z equal) make the
point-to-plane problem degenerate in z / roll / pitch: they are solved as a 3-DoF (x, y, yaw) problem.
"""
from __future__ import annotations

import math

import numpy as np
import open3d as o3d

from stages.geometry.scancontext import scan_context_distances, shift_to_yaw

_reg = o3d.pipelines.registration
_POINT_TO_PLANE = _reg.TransformationEstimationPointToPlane()

PLANAR_Z_TOLERANCE = 1e-3  # metres of z spread below which a cloud counts as a 2D scan
# Coarse passes from each yaw seed, as (correspondence distance / max_correspondence, iterations). Seeds
# carry no translation: one wide pass pulls in offsets up to ~5 m on KITTI (tried: 3x alone loses pairs
# from 3 m, a wide-then-narrow pair did no better than this).
COARSE_STAGES = ((8.0, 8),)
# Nearest-neighbour queries are the cost (~0.3 us each), so passes run on evenly strided subsets:
COARSE_MAX_POINTS = 300  # source points used to rank the seeds
COARSE_TARGET_MAX_POINTS = 1500  # target points for the coarse passes (cheaper KD-tree; the radius is wide anyway)
FINE_MAX_POINTS = 1000  # source points for the fine pass and for the reported scores
CONVERGED_CHANGE = 1e-5  # open3d stops when fitness and rmse change less than this between iterations
SEED_DEDUP_RAD = math.radians(2.0)
# After the fine pass, one more ICP iteration must move less than this fraction of max_correspondence and
# rotate less than this angle; more means ICP was still sliding when `iterations` ran out.
CONVERGED_STEP_FRACTION = 0.05
CONVERGED_STEP_RAD = math.radians(0.5)


def yaw_of(transform: np.ndarray) -> float:
    """Heading change of a 4x4 transform: atan2(R[1,0], R[0,0])."""
    return float(math.atan2(transform[1, 0], transform[0, 0]))


def _wrap(angle: float) -> float:
    wrapped = math.atan2(math.sin(angle), math.cos(angle))
    return math.pi if wrapped <= -math.pi + 1e-12 else wrapped


def _yaw_transform(yaw: float) -> np.ndarray:
    transform = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    transform[:2, :2] = [[c, -s], [s, c]]
    return transform


def _rejected(reason: str) -> dict:
    return {"ok": False, "reason": reason, "fitness": 0.0, "rmse": math.inf,
            "transform": np.eye(4), "yaw": 0.0}


def _clean_cloud(xyz, normals, name: str) -> tuple[np.ndarray, np.ndarray] | str:
    """Finite points with unit normals as float64 arrays, or the reason they are unusable."""
    xyz = np.asarray(xyz, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if xyz.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        return f"malformed input: {name} points must be (M, 3), got {xyz.shape}"
    if normals.shape != xyz.shape:
        return f"malformed input: {name} normals {normals.shape} do not match points {xyz.shape}"
    length = np.linalg.norm(normals, axis=1)
    keep = np.isfinite(xyz).all(axis=1) & np.isfinite(length) & (length > 1e-6)
    return xyz[keep], normals[keep] / length[keep, None]


def _planar_normals(xyz: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """In-plane unit normals for a flat scan; points whose given normal is mostly vertical get a 2D PCA one."""
    flat = normals.copy()
    flat[:, 2] = 0.0
    length = np.linalg.norm(flat, axis=1)
    bad = length < 0.5  # e.g. open3d estimate_normals on z = 0 data returns +-z
    if bad.any():
        from scipy.spatial import cKDTree

        k = min(8, len(xyz))
        _, neighbours = cKDTree(xyz[:, :2]).query(xyz[bad, :2], k=k)
        local = xyz[neighbours.reshape(-1, k)][:, :, :2]
        local = local - local.mean(axis=1, keepdims=True)
        _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
        flat[bad, :2] = vectors[:, :, 0]  # eigenvector of the smallest eigenvalue
        length[bad] = 1.0
    return flat / np.maximum(length, 1e-12)[:, None]


def _to_se2(transform: np.ndarray) -> np.ndarray:
    """Closest planar motion: keep yaw and x, y; drop roll, pitch and z."""
    planar = _yaw_transform(yaw_of(transform))
    planar[:2, 3] = transform[:2, 3]
    return planar


def _subsample(xyz: np.ndarray, max_points: int) -> np.ndarray:
    return xyz[:: max(1, math.ceil(len(xyz) / max_points))]


def _cloud(xyz: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def _icp(source, target, distance: float, init: np.ndarray, iterations: int, planar: bool):
    criteria = _reg.ICPConvergenceCriteria(relative_fitness=CONVERGED_CHANGE, relative_rmse=CONVERGED_CHANGE,
                                           max_iteration=iterations)
    result = _reg.registration_icp(source, target, distance, init, _POINT_TO_PLANE, criteria)
    transform = np.asarray(result.transformation)
    # Flat scans: the z / roll / pitch columns of the normal equations are zero, keep the motion in the plane.
    return (_to_se2(transform) if planar else transform.copy()), result.fitness, result.inlier_rmse, result


def _next_step(source_xyz: np.ndarray, target_xyz: np.ndarray, target_normals: np.ndarray,
               transform: np.ndarray, correspondences, planar: bool) -> np.ndarray:
    """The 4x4 update one more point-to-plane ICP iteration would apply after `transform`, from the
    correspondences ICP found there (open3d's linearisation: rotation Rz Ry Rx of the solved angles).

    Solving it here instead of calling registration_icp once more saves that call's KD-tree build of the
    target (a sixth of a LiDAR check's time on reverse:2000 submaps)."""
    pairs = np.asarray(correspondences)
    if len(pairs) < 6:
        return np.eye(4)
    p = source_xyz[pairs[:, 0]] @ transform[:3, :3].T + transform[:3, 3]
    n = target_normals[pairs[:, 1]]
    residual = np.einsum("ij,ij->i", p - target_xyz[pairs[:, 1]], n)
    jacobian = np.hstack([np.cross(p, n), n])  # d residual / d (rx, ry, rz, tx, ty, tz)
    columns = [2, 3, 4] if planar else list(range(6))  # flat scans: yaw, x, y (the others are zero)
    j = jacobian[:, columns]
    solved, *_ = np.linalg.lstsq(j.T @ j, -j.T @ residual, rcond=None)
    x = np.zeros(6)
    x[columns] = solved
    (cx, cy, cz), (sx, sy, sz) = np.cos(x[:3]), np.sin(x[:3])
    update = np.eye(4)
    update[:3, :3] = (np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
                      @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
                      @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]))
    update[:3, 3] = x[3:]
    return update


def _unique_seeds(yaw_seeds) -> list[float]:
    seeds: list[float] = []
    for seed in yaw_seeds:
        seed = _wrap(float(seed))
        if math.isfinite(seed) and all(abs(_wrap(seed - kept)) > SEED_DEDUP_RAD for kept in seeds):
            seeds.append(seed)
    # no seed given: a coarse compass search rather than trusting the identity
    return seeds or [0.0, math.pi / 2, math.pi, -math.pi / 2]


class PreparedCloud:
    """One downsampled cloud with normals, cleaned once; the open3d clouds ICP uses are built on first use.

    A frame takes part in many pairs of a verify shard (as SRC in some, DST in others): check_shard keeps
    one PreparedCloud per frame, so cleaning, subsampling and the numpy -> open3d copies happen once per
    frame instead of once per pair. The clouds are the same arrays either way: results are identical."""

    def __init__(self, xyz, normals):
        self._raw = (xyz, normals)
        cleaned = _clean_cloud(xyz, normals, "cloud")
        self.malformed = isinstance(cleaned, str)
        self.xyz, self.normals = (np.zeros((0, 3)), np.zeros((0, 3))) if self.malformed else cleaned
        self._flat: bool | None = None
        self._clouds: dict[str, o3d.geometry.PointCloud] = {}
        self._flat_xyz: np.ndarray | None = None
        self._flat_normals: np.ndarray | None = None

    def reason(self, name: str) -> str:
        """The rejection reason of a malformed cloud, naming it as the caller does ("src" / "dst")."""
        return _clean_cloud(*self._raw, name)

    @property
    def flat(self) -> bool:
        if self._flat is None:
            self._flat = bool(np.ptp(self.xyz[:, 2]) <= PLANAR_Z_TOLERANCE)
        return self._flat

    def _planar_arrays(self, with_normals: bool) -> tuple[np.ndarray, np.ndarray]:
        """The flat-scan variant: z set to 0 and, for a target, in-plane normals."""
        if self._flat_xyz is None:
            self._flat_xyz = self.xyz.copy()
            self._flat_xyz[:, 2] = 0.0
        if with_normals and self._flat_normals is None:
            self._flat_normals = _planar_normals(self._flat_xyz, self.normals)
        return self._flat_xyz, (self._flat_normals if with_normals else self.normals)

    def cloud(self, role: str, planar: bool) -> o3d.geometry.PointCloud:
        """role: target | coarse_target (with normals) | coarse_source | fine_source (points only)."""
        key = f"{role}/{planar}"
        found = self._clouds.get(key)
        if found is None:
            if planar:  # a source only gives its points to ICP: no normals needed
                xyz, normals = self._planar_arrays(with_normals=not role.endswith("source"))
            else:
                xyz, normals = self.xyz, self.normals
            if role == "target":
                found = _cloud(xyz, normals)
            elif role == "coarse_target":
                found = self.cloud("target", planar) if len(xyz) <= COARSE_TARGET_MAX_POINTS else _cloud(
                    _subsample(xyz, COARSE_TARGET_MAX_POINTS), _subsample(normals, COARSE_TARGET_MAX_POINTS))
            elif role == "coarse_source":
                found = _cloud(_subsample(xyz, COARSE_MAX_POINTS))
            elif role == "fine_source":
                found = _cloud(_subsample(xyz, FINE_MAX_POINTS))
            else:
                raise ValueError(f"unknown cloud role {role!r}")
            self._clouds[key] = found
        return found


def register_lidar_pair(src_xyz, src_normals, dst_xyz, dst_normals, yaw_seeds: list[float], *,
                        max_correspondence: float = 1.0, iterations: int = 30, min_points: int = 50) -> dict:
    """Register SRC onto DST (both downsampled, with normals) starting from each yaw seed.

    Returns {ok, reason, fitness, rmse, transform, yaw}: `transform` (4x4 float64) maps SRC points into the
    DST frame (p_dst = T @ p_src), `yaw` is its heading; fitness = share of SRC points with a DST point
    within max_correspondence, rmse = RMS distance of those (metres), both over an even stride of at most
    FINE_MAX_POINTS source points. Rejections (ok False) carry a reason ("too few points ...",
    "no correspondences within max_correspondence", "did not converge", "malformed input: ...") with
    fitness 0, rmse inf and the identity ("did not converge" keeps its fitness and rmse).
    Seeds are radians of the rotation of SRC into DST, as yaw_seeds_from_scan_context(sc_src, sc_dst)
    returns them; an empty list means four seeds 90 degrees apart. Non-finite points are dropped.
    """
    return register_prepared(PreparedCloud(src_xyz, src_normals), PreparedCloud(dst_xyz, dst_normals),
                             yaw_seeds, max_correspondence=max_correspondence, iterations=iterations,
                             min_points=min_points)


def register_prepared(source: PreparedCloud, target_cloud: PreparedCloud, yaw_seeds: list[float], *,
                      max_correspondence: float = 1.0, iterations: int = 30, min_points: int = 50,
                      transform_seeds: tuple = ()) -> dict:
    """register_lidar_pair on clouds prepared once (PreparedCloud), e.g. reused across the pairs of a shard.

    transform_seeds: 4x4 initial poses (with a translation, e.g. bev_seed's) tried beside the yaw seeds; with
    yaw_seeds empty and transform_seeds given, only those are tried."""
    for cleaned, name in ((source, "src"), (target_cloud, "dst")):
        if cleaned.malformed:
            return _rejected(cleaned.reason(name))
    src, dst = source.xyz, target_cloud.xyz
    if len(src) < min_points or len(dst) < min_points:
        return _rejected(f"too few points (src {len(src)}, dst {len(dst)}, need {min_points})")

    planar = source.flat and target_cloud.flat
    z_offset = float(dst[:, 2].mean() - src[:, 2].mean()) if planar else 0.0
    target = target_cloud.cloud("target", planar)
    coarse_target = target_cloud.cloud("coarse_target", planar)
    coarse_source = source.cloud("coarse_source", planar)
    fine_source = source.cloud("fine_source", planar)

    # Rank the seeds by the truncated quadratic score mean(max(0, 1 - d^2 / D^2)) of their last coarse
    # pass, which is fitness * (1 - rmse^2 / D^2): overlap counts, but so does how tight it is.
    best_transform, best_score = None, -1.0
    starts = [np.asarray(t, np.float64) for t in transform_seeds]
    if yaw_seeds or not starts:
        starts += [_yaw_transform(seed) for seed in _unique_seeds(yaw_seeds)]
    for transform in starts:
        for factor, stage_iterations in COARSE_STAGES:
            distance = factor * max_correspondence
            transform, fitness, rmse, _ = _icp(coarse_source, coarse_target, distance, transform,
                                               stage_iterations, planar)
        score = fitness * (1.0 - (rmse / distance) ** 2)
        if score > best_score:
            best_transform, best_score = transform, score

    # Fine pass; the step one more iteration would take says whether ICP had settled.
    transform, fitness, rmse, fine = _icp(fine_source, target, max_correspondence, best_transform, iterations,
                                          planar)
    if fitness <= 0.0:
        return _rejected("no correspondences within max_correspondence")
    update = _next_step(np.asarray(fine_source.points), np.asarray(target.points), np.asarray(target.normals),
                        np.asarray(fine.transformation), fine.correspondence_set, planar)
    step = np.linalg.inv(transform) @ update @ transform
    step_angle = math.acos(max(-1.0, min(1.0, (np.trace(step[:3, :3]) - 1.0) / 2.0)))
    moved = np.linalg.norm(step[:3, 3])
    if moved > CONVERGED_STEP_FRACTION * max_correspondence or step_angle > CONVERGED_STEP_RAD:
        result = _rejected("did not converge")
        result.update(fitness=float(fitness), rmse=float(rmse))
        return result
    final = transform.copy()
    final[2, 3] += z_offset
    return {"ok": True, "reason": "", "fitness": float(fitness), "rmse": float(rmse),
            "transform": final, "yaw": yaw_of(final)}


def yaw_seeds_from_scan_context(sc_src: np.ndarray, sc_dst: np.ndarray, extra: int = 1) -> list[float]:
    """Yaw seeds (rad) rotating SRC into DST: the best Scan Context shift, its +pi twin, and up to `extra` more.

    The extra seeds are the next best shifts that are local minima of the shift distance and at least
    3 sectors from every seed already chosen (near-symmetric streets give two or more good shifts).
    """
    distances = scan_context_distances(sc_dst, sc_src)  # query = DST, candidate = SRC
    sectors = len(distances)
    order = np.argsort(distances, kind="stable")
    best = int(order[0])
    chosen_shifts = [best]
    seeds = [shift_to_yaw(best, sectors), _wrap(shift_to_yaw(best, sectors) + math.pi)]
    chosen_shifts.append((best + sectors // 2) % sectors)
    if extra <= 0:
        return seeds
    # distances[s] <= both circular neighbours (np.roll by +1 and -1, without the two copies)
    previous = np.concatenate((distances[-1:], distances[:-1]))
    following = np.concatenate((distances[1:], distances[:1]))
    is_local_min = ((distances <= previous) & (distances <= following)).tolist()
    for shift in order[1:].tolist():
        if len(seeds) >= 2 + extra:
            break
        if not is_local_min[shift]:
            continue
        gap = min(min(abs(shift - c), sectors - abs(shift - c)) for c in chosen_shifts)
        if gap >= 3:
            chosen_shifts.append(shift)
            seeds.append(shift_to_yaw(shift, sectors))
    return seeds
