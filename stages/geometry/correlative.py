"""Global correlative scan matching for 2D laser: a scan against a likelihood field of a (sub)map.

Olson, "Real-Time Correlative Scan Matching" (ICRA 2009); the multi-resolution branch-and-bound of
Cartographer (Hess et al., ICRA 2016). The candidate's points are rasterised; a distance transform
(cv2.distanceTransform) gives each cell the likelihood exp(-d^2 / 2 sigma^2) of a return there. The query
scan is searched over the full 360 degrees and a translation window: every rotation is scored at the
coarsest level of a max-pooled pyramid (level h = max of the field over 2^h x 2^h cells, an upper bound of
every translation in the block), the best `beam` candidates are split into their four children level by
level, and the best few at full resolution are refined by point-to-line ICP. Score = share of the query's
points within `inlier_distance` of the map after refinement; the mean likelihood is returned too, and the
mean likelihood at the best search result of another pose (second_likelihood: how well the scan fits
elsewhere, high in corridors and symmetric rooms).

polish refines an accepted pose at one voxel's precision where the field's width leaves a plateau (a slide
along the weakest direction, then ICP at one voxel); search_near_heading searches a wider window at headings
near an accepted pose's (does the scan fit better farther away than the window admits?).

Vectorised: one numpy gather per level over all (rotation, translation, point) triples; no per-point loops.
Poses are 3x3 SE(2) matrices mapping query points into the map's frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


MODE_SIGMAS = 6.0
POLISH_SLIDE_STEPS = 12  # polish: slides tried each way along the weakest direction, half a voxel apart


@dataclass(frozen=True)
class MatchParams:
    resolution: float  # metres per cell of the finest level
    sigma: float  # metres; likelihood field width
    reach: float  # metres; query points farther from the sensor are not used
    inlier_distance: float  # metres; the score counts query points this close to the map
    window: float = 2.5  # metres; translations searched: [-window, window]^2
    angle_step_deg: float = 1.0
    levels: int = 3  # pyramid levels above the finest (top block = 2^levels cells)
    beam: int = 384  # candidates kept per level
    coarse_points: int = 72  # query points used by the search (even stride); all are used to score
    refine: int = 8  # best search results rescored with all points; the best of them is refined by ICP
    icp_iterations: int = 8
    min_points: int = 10
    mode_distance: float = 1.0  # metres; search results this far from the best pose are another pose ...
    mode_angle_deg: float = 10.0  # ... and so are those turned this much (second_likelihood)

    @property
    def half_extent(self) -> float:
        """Half the side of every field grid (all fields of one sequence share the grid)."""
        return self.reach + self.window + (2 ** self.levels + 2) * self.resolution

    @property
    def inlier_likelihood(self) -> float:
        """The field's likelihood at inlier_distance from the map: a point scoring at least this is an inlier."""
        return math.exp(-0.5 * (self.inlier_distance / self.sigma) ** 2)

    @property
    def cells(self) -> int:
        return int(math.ceil(2 * self.half_extent / self.resolution))

    @property
    def thetas(self) -> np.ndarray:
        count = int(round(360.0 / self.angle_step_deg))
        return np.arange(count) * (2 * math.pi / count) - math.pi


def params_from_settings(derived: dict, **overrides) -> MatchParams:
    """MatchParams from sensor_settings.derive_settings of a planar sequence."""
    base = {"resolution": derived["grid_resolution"], "sigma": derived["likelihood_sigma"],
            "reach": derived["reach"], "inlier_distance": 2.0 * derived["voxel"],
            "min_points": derived["min_points"],
            # another pose lies outside the best one's peak: MODE_SIGMAS field widths away (0.8-1.3 m indoors on
            # the CARMEN logs, 3.6 m on freiburg-campus, whose 0.6 m field makes a 1 m step the peak's shoulder)
            "mode_distance": MODE_SIGMAS * derived["likelihood_sigma"]}
    base.update(overrides)
    return MatchParams(**base)


def _planar_normals(xy: np.ndarray, k: int = 7) -> np.ndarray:
    from scipy.spatial import cKDTree

    k = min(k, len(xy))
    if k < 2:
        return np.tile([1.0, 0.0], (len(xy), 1))
    _, idx = cKDTree(xy).query(xy, k=k)
    local = xy[idx.reshape(len(xy), k)]
    local = local - local.mean(axis=1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
    return vectors[:, :, 0]


@dataclass
class Field:
    """Likelihood pyramid of one map (levels[h] is max-pooled over 2^h cells), its points and KD-tree."""
    levels: list
    points: np.ndarray
    normals: np.ndarray
    tree: object = field(repr=False)

    @property
    def size(self) -> int:
        return len(self.points)


def likelihood_field(points_xy: np.ndarray, p: MatchParams) -> Field:
    import cv2
    from scipy.spatial import cKDTree

    n, extent = p.cells, p.half_extent
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1) & (np.abs(pts) < extent).all(axis=1)]
    free = np.full((n, n), 255, dtype=np.uint8)
    cells = np.floor((pts + extent) / p.resolution).astype(np.int64)
    cells = cells[((cells >= 0) & (cells < n)).all(axis=1)]
    free[cells[:, 1], cells[:, 0]] = 0  # row = y, column = x
    if len(cells):
        dist = cv2.distanceTransform(free, cv2.DIST_L2, 5) * p.resolution
        lik = np.exp(-0.5 * (dist / p.sigma) ** 2).astype(np.float32)
    else:
        lik = np.zeros((n, n), dtype=np.float32)
    levels = [lik]
    for h in range(1, p.levels + 1):
        size = 2 ** h  # block [y, y + size) x [x, x + size): anchor at the kernel's top-left
        levels.append(cv2.dilate(lik, np.ones((size, size), np.uint8), anchor=(0, 0),
                                 borderType=cv2.BORDER_CONSTANT, borderValue=0))
    normals = _planar_normals(pts) if len(pts) else np.zeros((0, 2))
    return Field(levels=levels, points=pts, normals=normals, tree=cKDTree(pts) if len(pts) else None)


@dataclass
class Query:
    """A scan prepared for the search: its points within reach and, for every rotation, the flat cell index
    of each search point at translation (-window, -window)."""
    points: np.ndarray
    base: np.ndarray  # (rotations, coarse_points) int64


def prepare_query(points_xy: np.ndarray, p: MatchParams) -> Query:
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    pts = pts[np.linalg.norm(pts, axis=1) <= p.reach]
    coarse = pts[:: max(1, math.ceil(len(pts) / p.coarse_points))]
    th = p.thetas
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    rx = c * coarse[None, :, 0] - s * coarse[None, :, 1]
    ry = s * coarse[None, :, 0] + c * coarse[None, :, 1]
    shift = p.half_extent - p.window
    cx = np.floor((rx + shift) / p.resolution).astype(np.int64)
    cy = np.floor((ry + shift) / p.resolution).astype(np.int64)
    return Query(points=pts, base=(cy * p.cells + cx).astype(np.int32))


def _second_mode(rot: np.ndarray, tx: np.ndarray, ty: np.ndarray, score: np.ndarray, p: MatchParams):
    """(rotation index, tx, ty) of the best level-0 candidate that is another pose than the best one (farther
    than mode_distance or mode_angle_deg from it), or None. A corridor or a symmetric room fits a scan at
    several poses; a place that is recognised fits it at one."""
    if len(score) < 2:
        return None
    best = int(np.argmax(score))
    steps = len(p.thetas)
    turn = np.abs(rot - rot[best]) % steps
    turn = np.minimum(turn, steps - turn) * p.angle_step_deg
    shift = np.hypot(tx - tx[best], ty - ty[best]) * p.resolution
    other = np.flatnonzero((turn > p.mode_angle_deg) | (shift > p.mode_distance))
    if len(other) == 0:
        return None
    k = other[np.argmax(score[other])]
    return int(rot[k]), int(tx[k]), int(ty[k])


def _search(query: Query, fld: Field, p: MatchParams):
    """(rotation index into query.base, tx, ty cells, level-0 score) of the best candidates and the best
    candidate of another pose (_second_mode)."""
    n, top = p.cells, 2 ** p.levels
    last = int(round(2 * p.window / p.resolution))  # translation cells 0..last
    steps = np.arange(0, last + 1, top)
    ty, tx = (a.ravel() for a in np.meshgrid(steps, steps, indexing="ij"))
    rotations = len(query.base)
    # the top level scores every rotation at every block: one broadcast sum, row r * blocks + block
    cells = (query.base[:, None, :] + (ty * n + tx).astype(np.int32)[None, :, None]).reshape(-1, query.base.shape[1])
    rot = np.repeat(np.arange(rotations), len(tx))
    tx, ty = np.tile(tx, rotations), np.tile(ty, rotations)
    for h in range(p.levels, -1, -1):
        flat = fld.levels[h].ravel()
        if h < p.levels:
            score = flat[query.base[rot] + (ty * n + tx).astype(np.int32)[:, None]].sum(axis=1)
        else:  # in the grid by construction; take is faster than indexing on this large gather
            score = np.take(flat, cells, mode="clip").sum(axis=1)
        if h == 0:
            alt = _second_mode(rot, tx, ty, score, p)
        count = p.beam if h else p.refine
        keep = np.argpartition(-score, count)[:count] if len(score) > count else np.arange(len(score))
        rot, tx, ty, score = rot[keep], tx[keep], ty[keep], score[keep]
        if h == 0:
            return rot, tx, ty, score, alt
        half = 2 ** (h - 1)
        dx, dy = np.array([0, half, 0, half]), np.array([0, 0, half, half])
        rot = np.repeat(rot, 4)
        tx, ty = (np.repeat(tx, 4) + np.tile(dx, len(keep)), np.repeat(ty, 4) + np.tile(dy, len(keep)))
        inside = (tx <= last) & (ty <= last)
        rot, tx, ty = rot[inside], tx[inside], ty[inside]
    raise AssertionError("unreachable")


def _se2(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def icp_point_to_line(src: np.ndarray, fld: Field, pose: np.ndarray, max_distance: float,
                      iterations: int, prior_translation: np.ndarray | None = None,
                      prior_weight: float = 0.0) -> np.ndarray:
    """Refine pose (3x3) mapping src into the field's map: point-to-line Gauss-Newton, nearest neighbours
    within max_distance (halved down to the last third of the iterations).

    prior_translation (2,) with prior_weight > 0 adds prior_weight * |t - prior_translation|^2 to the
    residuals: along a corridor the lines constrain nothing, so the prior decides there, while where the
    scene constrains the pose hundreds of points outweigh it (the degenerate directions of Zhang et al.,
    ICRA 2016; the translation cost of Cartographer's real-time correlative matcher)."""
    pose = pose.copy()
    prior = np.diag([0.0, prior_weight, prior_weight]) if prior_translation is not None else None
    for it in range(iterations):
        distance = max_distance * (2.0 if it < iterations // 3 else 1.0)
        q = src @ pose[:2, :2].T + pose[:2, 2]
        d, j = fld.tree.query(q, distance_upper_bound=distance)
        m = np.isfinite(d)
        if m.sum() < 3:
            break
        q, nrm, tgt = q[m], fld.normals[j[m]], fld.points[j[m]]
        r = np.einsum("ij,ij->i", q - tgt, nrm)
        jac = np.stack([nrm[:, 1] * q[:, 0] - nrm[:, 0] * q[:, 1], nrm[:, 0], nrm[:, 1]], axis=1)
        w = 1.0 / np.maximum(1.0, np.abs(r) / (0.5 * max_distance))  # Huber-like
        a = jac.T @ (jac * w[:, None]) + 1e-9 * np.eye(3)
        b = -(jac.T @ (w * r))
        if prior is not None:  # the update moves t to R(dtheta) t + (dx, dy): to first order, pull (dx, dy)
            a, b = a + prior, b + prior @ np.r_[0.0, np.asarray(prior_translation) - pose[:2, 2]]
        dtheta, dx, dy = np.linalg.solve(a, b)
        pose = _se2(dx, dy, dtheta) @ pose
        if abs(dtheta) < 1e-5 and math.hypot(dx, dy) < 1e-4:
            break
    return pose


def _field_values(src: np.ndarray, fld: Field, poses: np.ndarray, p: MatchParams) -> np.ndarray:
    """(len(poses), len(src)) finest-level likelihood of src under each pose (0 outside the grid)."""
    q = np.einsum("kij,nj->kni", poses[:, :2, :2], src) + poses[:, None, :2, 2]
    c = np.floor((q + p.half_extent) / p.resolution).astype(np.int64)
    inside = ((c >= 0) & (c < p.cells)).all(axis=2)
    flat = np.where(inside, c[..., 1] * p.cells + c[..., 0], 0)
    return np.where(inside, fld.levels[0].ravel()[flat], 0.0)


def line_fit(src: np.ndarray, fld: Field, poses: np.ndarray, max_distance: float,
             reach: float = float("inf")) -> np.ndarray:
    """(K,) how well the points src (M, 2) lie on the map's lines under each of the poses (K, 3, 3): the mean
    of max(0, 1 - r / max_distance), r the point-to-line distance to the nearest map point within
    2 max_distance (ICP's residual). Unlike the likelihood field it does not change when a scan slides along
    a wall whose far, grazing points are sparse. Only points that every pose puts within reach metres of the
    map's origin count: one beyond what the map's sensor could see is no evidence either way."""
    src, poses = np.asarray(src, dtype=np.float64), np.asarray(poses, dtype=np.float64)
    mapped = np.einsum("kij,nj->kni", poses[:, :2, :2], src) + poses[:, None, :2, 2]
    seen = (np.linalg.norm(mapped, axis=2) <= reach).all(axis=0)
    if not seen.any() or len(fld.points) == 0:
        return np.zeros(len(poses))
    fit = []
    for q in mapped[:, seen]:
        d, j = fld.tree.query(q, distance_upper_bound=2.0 * max_distance)
        near = np.isfinite(d)
        r = np.full(len(q), np.inf)
        r[near] = np.abs(np.einsum("ij,ij->i", q[near] - fld.points[j[near]], fld.normals[j[near]]))
        fit.append(float(np.maximum(0.0, 1.0 - r / max_distance).mean()))
    return np.asarray(fit)


def _seeds(rot: np.ndarray, tx: np.ndarray, ty: np.ndarray, p: MatchParams) -> np.ndarray:
    """3x3 poses of search results (rotation index, translation cells from (-window, -window))."""
    theta = p.thetas[rot]
    seeds = np.zeros((len(rot), 3, 3))
    seeds[:, 0, 0], seeds[:, 0, 1], seeds[:, 1, 0], seeds[:, 1, 1] = (np.cos(theta), -np.sin(theta),
                                                                      np.sin(theta), np.cos(theta))
    seeds[:, 0, 2], seeds[:, 1, 2], seeds[:, 2, 2] = -p.window + tx * p.resolution, -p.window + ty * p.resolution, 1
    return seeds


def _subsample(pts: np.ndarray, count: int) -> np.ndarray:
    return pts[:: max(1, math.ceil(len(pts) / count))]


def match(query: Query, fld: Field, p: MatchParams) -> dict:
    """Search query over 360 degrees and the window against fld; {ok, reason, score, likelihood, pose, yaw}.

    The `refine` best search results are rescored with all query points, the best is refined by ICP (kept
    only if ICP does not lower its likelihood). score = share of the query's points within inlier_distance
    of the map (read off the distance field), likelihood = their mean likelihood."""
    if len(query.points) < p.min_points or fld.size < p.min_points:
        return {"ok": False, "reason": f"too few points (query {len(query.points)}, map {fld.size}, "
                f"need {p.min_points})", "score": 0.0, "likelihood": 0.0, "pose": np.eye(3), "yaw": 0.0}
    rot, tx, ty, _, alt = _search(query, fld, p)
    seeds = _seeds(np.asarray(rot), np.asarray(tx), np.asarray(ty), p)
    src = query.points
    best = int(np.argmax(_field_values(src, fld, seeds, p).mean(axis=1)))
    second = 0.0 if alt is None else float(_field_values(src, fld, _seeds(*map(np.atleast_1d, alt), p), p).mean())
    seed = seeds[best]
    pose = icp_point_to_line(_subsample(src, 256), fld, seed, p.inlier_distance, p.icp_iterations)
    if np.abs(pose[:2, 2]).max() > p.window + 2 * p.resolution:  # ICP slid out of the window
        pose = seed
    values = _field_values(src, fld, np.stack([seed, pose]), p)
    if values[1].mean() < values[0].mean():
        pose, values = seed, values[:1]
    vals = values[-1]
    return {"ok": True, "reason": "", "score": float((vals >= p.inlier_likelihood).mean()), "likelihood": float(vals.mean()),
            "second_likelihood": second, "pose": pose, "yaw": float(math.atan2(pose[1, 0], pose[0, 0]))}


def mean_likelihood(points_xy: np.ndarray, fld: Field, poses: np.ndarray, p: MatchParams) -> np.ndarray:
    """(K,) mean finest-level likelihood of the points under each of the poses (K, 3, 3)."""
    return _field_values(np.asarray(points_xy, dtype=np.float64), fld, np.asarray(poses, dtype=np.float64), p).mean(axis=1)


def search_near_heading(query: Query, fld: Field, yaw: float, p: MatchParams, turn_deg: float
                        ) -> tuple[float, np.ndarray]:
    """(mean likelihood, 3x3 pose) of the best pose of the query over p's window at the headings within
    turn_deg of yaw, refined by ICP as in match; query and fld are prepared with the same p."""
    if len(query.points) < p.min_points or fld.size < p.min_points:
        return 0.0, np.eye(3)
    turn = np.abs((p.thetas - yaw + math.pi) % (2 * math.pi) - math.pi)
    headings = np.flatnonzero(turn <= math.radians(turn_deg) + 1e-9)
    rot, tx, ty, _, _ = _search(Query(points=query.points, base=query.base[headings]), fld, p)
    seeds = _seeds(headings[np.asarray(rot)], np.asarray(tx), np.asarray(ty), p)
    src = query.points
    seed = seeds[int(np.argmax(mean_likelihood(src, fld, seeds, p)))]
    refined = icp_point_to_line(_subsample(src, 256), fld, seed, p.inlier_distance, p.icp_iterations)
    values = mean_likelihood(src, fld, np.stack([seed, refined]), p)
    best = int(np.argmax(values))
    return float(values[best]), (seed, refined)[best]


def weakest_direction(src: np.ndarray, fld: Field, pose: np.ndarray, distance: float) -> np.ndarray | None:
    """(2,) unit vector: the translation the map's lines constrain least at pose (the smallest eigenvector of
    the sum of n n^T over the map normals matched within distance; Zhang et al., ICRA 2016), or None."""
    d, j = fld.tree.query(src @ pose[:2, :2].T + pose[:2, 2], distance_upper_bound=distance)
    near = np.isfinite(d)
    if near.sum() < 3:
        return None
    normals = fld.normals[j[near]]
    return np.linalg.eigh(normals.T @ normals)[1][:, 0]


def polish(src: np.ndarray, fld: Field, pose: np.ndarray, p: MatchParams) -> np.ndarray:
    """pose (3x3, src into the map) refined at one voxel's precision: slid along its weakest direction to
    where the points lie best on the map's lines (line_fit at half inlier_distance, POLISH_SLIDE_STEPS each
    way, half a voxel apart), then point-to-line ICP at that distance; kept only if the line fit improves.

    The search and match's ICP work at the likelihood field's width (1.5 voxels), so along a path or a
    corridor the peak is a plateau and a pose 1-2 m off it scores the same: freiburg-campus's 0.6 m field left
    36 of 1,358 verified closures more than 1 m off (15 after this)."""
    distance = 0.5 * p.inlier_distance
    weak = weakest_direction(src, fld, pose, p.inlier_distance)
    if weak is None:
        return pose
    shifts = np.arange(-POLISH_SLIDE_STEPS, POLISH_SLIDE_STEPS + 1) * (0.5 * distance)
    slid = np.repeat(pose[None], len(shifts), axis=0)
    slid[:, :2, 2] += shifts[:, None] * weak[None]
    start = slid[int(np.argmax(line_fit(src, fld, slid, distance, p.reach)))]
    refined = icp_point_to_line(_subsample(src, 256), fld, start, distance, p.icp_iterations)
    before, after = line_fit(src, fld, np.stack([pose, refined]), distance, p.reach)
    return refined if after > before else pose


def mirrored(points_xy: np.ndarray) -> np.ndarray:
    """The scan reflected about the sensor's x axis: the scene's statistics, no rigid motion of it."""
    out = np.array(points_xy, dtype=np.float64, copy=True)
    out[:, 1] *= -1.0
    return out


def to_3x3(pose: np.ndarray) -> np.ndarray:
    """The planar part of a 4x4 pose (a row-major list of 16 numbers too) as a 3x3 SE(2) matrix."""
    return np.asarray(pose, dtype=np.float64).reshape(4, 4)[[0, 1, 3]][:, [0, 1, 3]]


def to_4x4(pose: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:2, :2] = pose[:2, :2]
    out[:2, 3] = pose[:2, 2]
    return out
