"""A procedural town and a revisiting drive through it, rendered as 360 deg LiDAR scans or panoramas.

The simulator writes the generic dataset layout (dataset.toml, scans/*.bin | images/*.png, poses.txt,
timestamps.txt) so that the whole pipeline, and its evaluation against ground truth, can run without
real data. Everything is deterministic from the seed: the world, the route, the sensor noise.

World: an axis-aligned but irregular street grid. Blocks are raised sidewalk slabs carrying buildings
(varied footprint, height, setback, facade pattern), walls on empty lots, trees, street lamps, parked
cars; some blocks are parks. Geometry is one triangle soup in an open3d RaycastingScene; a per-triangle
object index gives each hit its material (colour, LiDAR reflectivity, procedural pattern).

Route: an exploration walk on the grid (about the first 45 % of the frames, preferring streets not yet
driven), then replays of earlier stretches, alternately in the opposite and in the same direction,
joined by transits that also cross earlier streets at ~90 deg. Corners are rounded; each traversal gets
its own lateral offset and heading jitter so revisits are never pixel-identical.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.errors import PipelineError

# ---------------------------------------------------------------------------------------------------
# Materials: pattern ids (procedural textures evaluated at the hit point's world coordinates)
P_GROUND, P_SIDEWALK, P_WINDOWS, P_BRICKS, P_BANDS, P_FOLIAGE, P_BARK, P_POLE, P_CAR, P_GLASS, P_WALL = range(11)

SENSOR_HEIGHT_M = 1.7
FRAME_PERIOD_S = 0.1  # 10 Hz, ~1 m per frame -> ~36 km/h
WORLD_MARGIN_M = 40.0  # town continues this far beyond the outermost streets


@dataclass
class World:
    """A built town: the ray-casting scene plus what is needed to shade hits and to plan routes."""

    seed: int
    extent_m: float
    street_xs: np.ndarray  # x of the north-south streets (sorted)
    street_ys: np.ndarray  # y of the east-west streets (sorted)
    half_width_x: np.ndarray  # half road width of each north-south street
    half_width_y: np.ndarray
    scene: object  # o3d.t.geometry.RaycastingScene
    triangle_object: np.ndarray  # (T,) int32 object index of every triangle
    object_color: np.ndarray  # (O, 3) float64 albedo base colour in [0, 1]
    object_reflectivity: np.ndarray  # (O,) LiDAR reflectivity in [0, 1]
    object_pattern: np.ndarray  # (O,) int pattern id
    object_params: np.ndarray  # (O, 4) pattern parameters

    @property
    def n_triangles(self) -> int:
        return int(self.triangle_object.shape[0])



# ---------------------------------------------------------------------------------------------------
# Mesh building: all primitives are appended to one triangle soup with an object index per triangle

_BOX_CORNERS = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
                        dtype=np.float64)
_BOX_QUADS = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (3, 0, 4, 7), (1, 2, 6, 5)]
_BOX_TRIS = np.array([t for a, b, c, d in _BOX_QUADS for t in ((a, b, c), (a, c, d))], dtype=np.int64)


def _prism_template(sides: int = 6) -> tuple[np.ndarray, np.ndarray]:
    ang = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    verts = np.concatenate([np.c_[ring, np.zeros(sides)], np.c_[ring, np.ones(sides)], [[0, 0, 1]]])
    tris = []
    for k in range(sides):
        k2 = (k + 1) % sides
        tris += [(k, k2, sides + k2), (k, sides + k2, sides + k), (sides + k, sides + k2, 2 * sides)]
    return verts, np.array(tris, dtype=np.int64)


def _sphere_template(rings: int = 4, segments: int = 8) -> tuple[np.ndarray, np.ndarray]:
    verts = [[0.0, 0.0, 1.0]]
    for r in range(1, rings):
        theta = np.pi * r / rings
        for s in range(segments):
            phi = 2 * np.pi * s / segments
            verts.append([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])
    verts.append([0.0, 0.0, -1.0])
    bottom = len(verts) - 1
    tris = []
    for s in range(segments):
        tris.append((0, 1 + s, 1 + (s + 1) % segments))
    for r in range(rings - 2):
        a0, b0 = 1 + r * segments, 1 + (r + 1) * segments
        for s in range(segments):
            s2 = (s + 1) % segments
            tris += [(a0 + s, b0 + s, b0 + s2), (a0 + s, b0 + s2, a0 + s2)]
    last = 1 + (rings - 2) * segments
    for s in range(segments):
        tris.append((last + s, bottom, last + (s + 1) % segments))
    return np.array(verts), np.array(tris, dtype=np.int64)


_PRISM = _prism_template(6)
_SPHERE = _sphere_template(4, 8)


class _MeshBuilder:
    """Collects objects (materials) and their primitives; emits one vertex/triangle array pair."""

    def __init__(self) -> None:
        self.colors: list = []
        self.refl: list = []
        self.patterns: list = []
        self.params: list = []
        self.boxes: list = []  # (xmin, ymin, zmin, xmax, ymax, zmax, obj)
        self.prisms: list = []  # (cx, cy, z0, z1, radius, obj)
        self.spheres: list = []  # (cx, cy, cz, rx, ry, rz, obj)
        self.quads: list = []  # explicit triangles (for the ground)

    def material(self, color, reflectivity: float, pattern: int, params=(0.0, 0.0, 0.0, 0.0)) -> int:
        self.colors.append(np.clip(np.asarray(color, dtype=np.float64), 0.0, 1.0))
        self.refl.append(float(reflectivity))
        self.patterns.append(int(pattern))
        self.params.append(np.asarray(params, dtype=np.float64))
        return len(self.colors) - 1

    def box(self, x0, y0, z0, x1, y1, z1, obj: int) -> None:
        self.boxes.append((min(x0, x1), min(y0, y1), z0, max(x0, x1), max(y0, y1), z1, obj))

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        verts, tris, objs = [], [], []
        base = 0

        def emit(v: np.ndarray, t: np.ndarray, o: np.ndarray) -> None:
            nonlocal base
            verts.append(v)
            tris.append(t + base)
            objs.append(o)
            base += v.shape[0]

        for v, t, o in self.quads:
            emit(v, t, o)
        if self.boxes:
            b = np.asarray(self.boxes, dtype=np.float64)
            lo, hi = b[:, None, 0:3], b[:, None, 3:6]
            v = (lo + _BOX_CORNERS[None] * (hi - lo)).reshape(-1, 3)
            t = (_BOX_TRIS[None] + 8 * np.arange(len(b))[:, None, None]).reshape(-1, 3)
            emit(v, t, np.repeat(b[:, 6].astype(np.int32), 12))
        for (tv, tt), prims, kind in ((_PRISM, self.prisms, "prism"), (_SPHERE, self.spheres, "sphere")):
            if not prims:
                continue
            p = np.asarray(prims, dtype=np.float64)
            if kind == "prism":
                scale = np.stack([p[:, 4], p[:, 4], p[:, 3] - p[:, 2]], axis=1)
                offset = np.stack([p[:, 0], p[:, 1], p[:, 2]], axis=1)
            else:
                scale, offset = p[:, 3:6], p[:, 0:3]
            v = (tv[None] * scale[:, None] + offset[:, None]).reshape(-1, 3)
            t = (tt[None] + len(tv) * np.arange(len(p))[:, None, None]).reshape(-1, 3)
            emit(v, t, np.repeat(p[:, -1].astype(np.int32), len(tt)))
        return (np.concatenate(verts).astype(np.float32), np.concatenate(tris).astype(np.uint32),
                np.concatenate(objs).astype(np.int32))


# ---------------------------------------------------------------------------------------------------
# World generation

_FACADE_PALETTE = np.array([
    [0.82, 0.76, 0.64], [0.70, 0.70, 0.72], [0.66, 0.38, 0.30], [0.90, 0.88, 0.84], [0.52, 0.58, 0.66],
    [0.86, 0.78, 0.50], [0.60, 0.50, 0.42], [0.78, 0.60, 0.56], [0.45, 0.47, 0.44], [0.72, 0.80, 0.74],
])
_CAR_PALETTE = np.array([
    [0.8, 0.1, 0.1], [0.1, 0.2, 0.6], [0.9, 0.9, 0.9], [0.1, 0.1, 0.1], [0.6, 0.6, 0.62], [0.2, 0.5, 0.3],
    [0.9, 0.7, 0.1], [0.4, 0.25, 0.15],
])


def _mean_block_pitch(extent_m: float) -> float:
    return float(np.clip(extent_m / 3.5, 22.0, 46.0))


def world_extent_for(n_frames: int, frame_spacing_m: float = 1.0) -> float:
    """Side of the square street grid for a drive of n_frames: total street length ~0.8x the drive,
    so the exploration (~45 %) covers about half the town and revisits are of real earlier places."""
    target = 0.8 * n_frames * frame_spacing_m
    extent = 40.0
    while True:
        pitch = _mean_block_pitch(extent)
        if 2.0 * (extent / pitch + 1.0) * extent >= target or extent > 20000:
            return extent
        extent += 2.0


def _street_lines(rng: np.random.Generator, extent_m: float) -> np.ndarray:
    n_gaps = max(2, int(round(extent_m / _mean_block_pitch(extent_m))))
    gaps = rng.uniform(0.75, 1.25, n_gaps)
    gaps *= extent_m / gaps.sum()
    return -extent_m / 2 + np.concatenate([[0.0], np.cumsum(gaps)])


def _facade_material(mb: _MeshBuilder, rng: np.random.Generator) -> int:
    color = _FACADE_PALETTE[rng.integers(len(_FACADE_PALETTE))] * rng.uniform(0.8, 1.1) + rng.normal(0, 0.03, 3)
    pattern = int(rng.choice([P_WINDOWS, P_BRICKS, P_BANDS], p=[0.5, 0.3, 0.2]))
    params = (rng.uniform(2.2, 4.2), rng.uniform(2.8, 3.7), rng.uniform(0.35, 0.7), rng.uniform(0.0, 5.0))
    return mb.material(color, rng.uniform(0.2, 0.5), pattern, params)


def _add_tree(mb: _MeshBuilder, rng: np.random.Generator, x: float, y: float, bark: int, z0: float) -> None:
    trunk_h = rng.uniform(1.8, 3.2)
    r = rng.uniform(1.2, 2.1)
    mb.prisms.append((x, y, z0, z0 + trunk_h + 0.5 * r, rng.uniform(0.12, 0.22), bark))
    leaf = mb.material([rng.uniform(0.1, 0.3), rng.uniform(0.35, 0.6), rng.uniform(0.1, 0.25)], 0.35, P_FOLIAGE)
    mb.spheres.append((x, y, z0 + trunk_h + 0.8 * r, r, r * rng.uniform(0.85, 1.15), r * rng.uniform(0.9, 1.4), leaf))


def _add_lamp(mb: _MeshBuilder, rng: np.random.Generator, x: float, y: float, toward: tuple, z0: float,
              metal: int) -> None:
    h = rng.uniform(5.0, 8.0)
    mb.prisms.append((x, y, z0, z0 + h, 0.11, metal))
    arm = rng.uniform(0.8, 1.8)
    ax, ay = x + toward[0] * arm, y + toward[1] * arm
    mb.box(min(x, ax) - 0.06, min(y, ay) - 0.06, z0 + h - 0.15, max(x, ax) + 0.06, max(y, ay) + 0.06, z0 + h, metal)


def _add_car(mb: _MeshBuilder, rng: np.random.Generator, cx: float, cy: float, along_x: bool, glass: int) -> None:
    length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9)
    body_top = rng.uniform(0.95, 1.15)
    body = mb.material(_CAR_PALETTE[rng.integers(len(_CAR_PALETTE))] * rng.uniform(0.85, 1.1), 0.5, P_CAR)
    hl, hw = (length / 2, width / 2) if along_x else (width / 2, length / 2)
    mb.box(cx - hl, cy - hw, 0.25, cx + hl, cy + hw, body_top, body)
    cab = rng.uniform(0.45, 0.6)
    shift = rng.uniform(-0.3, 0.3) * length / 2
    sx, sy = (shift, 0.0) if along_x else (0.0, shift)
    chl, chw = (hl * 0.55, hw * 0.9) if along_x else (hl * 0.9, hw * 0.55)
    mb.box(cx + sx - chl, cy + sy - chw, body_top, cx + sx + chl, cy + sy + chw, body_top + cab, glass)


def _populate_side(mb: _MeshBuilder, rng: np.random.Generator, block: tuple, side: str, sidewalk: float,
                   mats: dict, park: bool) -> None:
    """Buildings, walls, trees, lamps along one street-facing side of a block, and parked cars in the road."""
    xl, xr, yl, yr = block
    # side frame: 'along' runs over [a0, a1]; 'edge' is the block boundary; 'inward' the sign into the block
    if side in ("S", "N"):
        a0, a1, edge, inward, along_x = xl, xr, (yl if side == "S" else yr), (1.0 if side == "S" else -1.0), True
        depth_avail = (yr - yl) / 2
    else:
        a0, a1, edge, inward, along_x = yl, yr, (xl if side == "W" else xr), (1.0 if side == "W" else -1.0), False
        depth_avail = (xr - xl) / 2

    def to_xy(a: float, c: float) -> tuple[float, float]:
        # (along, across-from-edge-inward) -> world x, y
        return (a, edge + inward * c) if along_x else (edge + inward * c, a)

    def rect(a_lo, a_hi, c_lo, c_hi, z0, z1, obj):
        x0, y0 = to_xy(a_lo, c_lo)
        x1, y1 = to_xy(a_hi, c_hi)
        mb.box(x0, y0, z0, x1, y1, z1, obj)

    slab_top = 0.15
    length = a1 - a0
    if not park:
        side_setback = 0.0 if rng.random() < 0.3 else rng.uniform(0.5, 3.0)
        a = a0
        while a < a1 - 2.0:
            w = min(rng.uniform(7.0, 18.0), a1 - a)
            if rng.random() < 0.1:  # empty lot, sometimes walled
                if rng.random() < 0.6:
                    wall = mb.material(np.array([0.6, 0.58, 0.55]) * rng.uniform(0.7, 1.2), 0.3, P_WALL,
                                       (rng.uniform(0.3, 0.5), rng.uniform(0.6, 1.0), 0, 0))
                    c = sidewalk + rng.uniform(0.0, 1.0)
                    rect(a, a + w, c, c + 0.3, slab_top, slab_top + rng.uniform(1.2, 3.0), wall)
            else:
                setback = side_setback + rng.uniform(0.0, 1.5)
                c0 = sidewalk + setback
                depth = float(np.clip(rng.uniform(8.0, 16.0), 2.0, max(2.0, depth_avail - c0)))
                u = rng.random()
                height = rng.uniform(28.0, 45.0) if u < 0.07 else 3.5 + 18.0 * rng.random() ** 1.6
                gap = rng.uniform(0.0, 1.5) if rng.random() < 0.5 else 0.0
                rect(a, a + w - gap, c0, c0 + depth, slab_top, slab_top + height, _facade_material(mb, rng))
            a += w
    # trees along the curb
    if rng.random() < 0.55 and length > 10:
        a = a0 + rng.uniform(3.0, 6.0)
        while a < a1 - 3.0:
            _add_tree(mb, rng, *to_xy(a, min(1.1, sidewalk * 0.45)), mats["bark"], slab_top)
            a += rng.uniform(7.0, 12.0)
    # street lamps with an arm over the road
    a = a0 + rng.uniform(2.0, 12.0)
    toward = (0.0, -inward) if along_x else (-inward, 0.0)
    while a < a1 - 2.0:
        _add_lamp(mb, rng, *to_xy(a, 0.4), toward, slab_top, mats["metal"])
        a += rng.uniform(18.0, 32.0)
    # parked cars in the road next to the curb
    density = 0.0 if rng.random() < 0.3 else rng.uniform(0.15, 0.6)
    a = a0 + 4.0
    while a < a1 - 4.0:
        if rng.random() < density:
            _add_car(mb, rng, *to_xy(a, -1.1), along_x, mats["car_glass"])
        a += rng.uniform(5.5, 7.0)


def _populate_park(mb: _MeshBuilder, rng: np.random.Generator, block: tuple, mats: dict) -> None:
    xl, xr, yl, yr = block
    hedge = mb.material([0.15, 0.4, 0.15], 0.35, P_FOLIAGE)
    wall = mb.material([0.55, 0.5, 0.45], 0.3, P_WALL, (0.35, 0.8, 0, 0))
    # low perimeter wall with gaps (entrances)
    for (x0, y0, x1, y1) in ((xl + 2, yl + 2, xr - 2, yl + 2.3), (xl + 2, yr - 2.3, xr - 2, yr - 2),
                             (xl + 2, yl + 2, xl + 2.3, yr - 2), (xr - 2.3, yl + 2, xr - 2, yr - 2)):
        if rng.random() < 0.8:
            mb.box(x0, y0, 0.15, x1, y1, 0.15 + rng.uniform(0.5, 1.0), wall)
    for x in np.arange(xl + 5, xr - 4, 6.0):
        for y in np.arange(yl + 5, yr - 4, 6.0):
            r = rng.random()
            if r < 0.5:
                _add_tree(mb, rng, x + rng.uniform(-2, 2), y + rng.uniform(-2, 2), mats["bark"], 0.15)
            elif r < 0.65:
                mb.box(x - 1.5, y - 0.5, 0.15, x + 1.5, y + 0.5, rng.uniform(0.8, 1.4), hedge)


def build_world(seed: int, extent_m: float) -> World:
    """A town whose street grid spans [-extent/2, extent/2]^2 (plus built-up margin), from the seed."""
    extent_m = float(extent_m)
    if not (np.isfinite(extent_m) and extent_m >= 20.0):
        raise PipelineError(f"world extent must be at least 20 m, got {extent_m}", where="extent_m")
    rng = np.random.default_rng([int(seed), 0x0A11D])
    xs, ys = _street_lines(rng, extent_m), _street_lines(rng, extent_m)
    hwx, hwy = rng.uniform(4.0, 5.5, len(xs)), rng.uniform(4.0, 5.5, len(ys))

    mb = _MeshBuilder()
    ground = mb.material([0.28, 0.28, 0.29], 0.12, P_GROUND)
    big = extent_m / 2 + 3000.0  # far enough that rays just below the horizon still hit ground
    mb.quads.append((np.array([[-big, -big, 0], [big, -big, 0], [big, big, 0], [-big, big, 0]], dtype=np.float64),
                     np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64), np.array([ground, ground], dtype=np.int32)))
    mats = {
        "bark": mb.material([0.35, 0.25, 0.15], 0.2, P_BARK),
        "metal": mb.material([0.5, 0.52, 0.55], 0.6, P_POLE),
        "car_glass": mb.material([0.08, 0.1, 0.12], 0.1, P_GLASS),
    }
    lo, hi = -extent_m / 2 - WORLD_MARGIN_M, extent_m / 2 + WORLD_MARGIN_M
    for i in range(len(xs) + 1):
        xl = xs[i - 1] + hwx[i - 1] if i > 0 else lo
        xr = xs[i] - hwx[i] if i < len(xs) else hi
        for j in range(len(ys) + 1):
            yl = ys[j - 1] + hwy[j - 1] if j > 0 else lo
            yr = ys[j] - hwy[j] if j < len(ys) else hi
            block = (xl, xr, yl, yr)
            sides = [s for s, ok in (("W", i > 0), ("E", i < len(xs)), ("S", j > 0), ("N", j < len(ys))) if ok]
            inner = 0 < i < len(xs) and 0 < j < len(ys)
            park = inner and min(xr - xl, yr - yl) > 15.0 and rng.random() < 0.12
            tiles = mb.material(np.array([0.62, 0.6, 0.57]) * rng.uniform(0.85, 1.1), 0.3, P_SIDEWALK,
                                (rng.uniform(0.5, 0.9), 0, 0, 0))
            mb.box(xl, yl, 0.0, xr, yr, 0.15, tiles)
            sidewalk = float(min(2.5, 0.2 * min(xr - xl, yr - yl)))
            for side in sides:
                _populate_side(mb, rng, block, side, sidewalk, mats, park)
            if park:
                _populate_park(mb, rng, block, mats)

    return _finish_world(mb, seed, extent_m, xs, ys, hwx, hwy)


def _finish_world(mb: _MeshBuilder, seed: int, extent_m: float, xs: np.ndarray, ys: np.ndarray,
                  hwx: np.ndarray, hwy: np.ndarray) -> World:
    import open3d as o3d

    verts, tris, tri_obj = mb.build()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(tris))
    return World(
        seed=int(seed), extent_m=float(extent_m), street_xs=np.asarray(xs, dtype=np.float64),
        street_ys=np.asarray(ys, dtype=np.float64), half_width_x=np.asarray(hwx, dtype=np.float64),
        half_width_y=np.asarray(hwy, dtype=np.float64), scene=scene, triangle_object=tri_obj,
        object_color=np.asarray(mb.colors), object_reflectivity=np.asarray(mb.refl),
        object_pattern=np.asarray(mb.patterns, dtype=np.int32), object_params=np.asarray(mb.params),
    )
