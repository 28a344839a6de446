"""A town built along given roads (any shape, e.g. a real car's trajectory), and what changes between visits.

Static: buildings facing the road (oriented along it, varied length, depth, height, setback and gaps), walls
on empty lots, trees along the curb, lamp posts. Nothing is placed on any road, so crossing and revisited
roads stay clear. Changing between visits (the drive is cut into blocks of frames; each block draws its own
state from the seed): which parking spaces hold a car and which car, pedestrians on the sidewalks, bins
moved or gone, and a few lamp posts moved. The world of a block is a `World` the renderers use unchanged.
"""
from __future__ import annotations

import math

import numpy as np

from stages.sim.world import P_CAR, P_FOLIAGE, P_POLE, P_WALL, World, _CAR_PALETTE, _MeshBuilder, \
    _facade_material

_BOX_UNIT = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
                     dtype=np.float64)
_BOX_FACES = np.array([(0, 3, 2), (0, 2, 1), (4, 5, 6), (4, 6, 7), (0, 1, 5), (0, 5, 4), (2, 3, 7), (2, 7, 6),
                       (3, 0, 4), (3, 4, 7), (1, 2, 6), (1, 6, 5)], dtype=np.int64)


class _Boxes:
    """Oriented boxes (centre, along-road direction, length, width, z0, z1, material) as one triangle soup."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, cx, cy, heading, length, width, z0, z1, obj) -> None:
        self.rows.append((cx, cy, heading, length, width, z0, z1, obj))

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.rows:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int32)
        b = np.asarray(self.rows, dtype=np.float64)
        u = _BOX_UNIT[None] - np.array([0.5, 0.5, 0.0])
        local = u * np.stack([b[:, 3], b[:, 4], b[:, 6] - b[:, 5]], axis=1)[:, None]
        c, s = np.cos(b[:, 2])[:, None], np.sin(b[:, 2])[:, None]
        x = b[:, 0:1] + c * local[..., 0] - s * local[..., 1]
        y = b[:, 1:2] + s * local[..., 0] + c * local[..., 1]
        z = b[:, 5:6] + local[..., 2]
        verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
        tris = (_BOX_FACES[None] + 8 * np.arange(len(b))[:, None, None]).reshape(-1, 3)
        return verts, tris, np.repeat(b[:, 7].astype(np.int32), 12)


class StreetTown:
    """The static town along `roads` and the per-block changing objects; `world(block)` builds a scene."""

    def __init__(self, roads: list[np.ndarray], half_widths: list[float], seed: int):
        from scipy.spatial import cKDTree

        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, 0x57EE7])
        self.mb = _MeshBuilder()
        mb = self.mb
        self.ground = mb.material([0.28, 0.28, 0.29], 0.12, 0)
        self.bark = mb.material([0.35, 0.25, 0.15], 0.2, 6)
        self.metal = mb.material([0.5, 0.52, 0.55], 0.6, P_POLE)
        self.glass = mb.material([0.08, 0.1, 0.12], 0.1, 9)
        self.car_mats = [mb.material(c, 0.5, P_CAR) for c in _CAR_PALETTE]
        self.person_mats = [mb.material(c, 0.35, P_WALL, (0.4, 0.8, 0, 0)) for c in
                            ([0.2, 0.2, 0.3], [0.6, 0.2, 0.2], [0.3, 0.4, 0.3], [0.7, 0.7, 0.6])]
        self.bin_mat = mb.material([0.2, 0.35, 0.2], 0.4, P_WALL, (0.3, 0.5, 0, 0))
        pts = np.concatenate(roads)
        widths = np.concatenate([np.full(len(r), w) for r, w in zip(roads, half_widths)])
        tree = cKDTree(pts)
        self.static = _Boxes()
        self.prisms: list[tuple] = []  # static cylinders (tree trunks)
        self.spheres: list[tuple] = []
        self.parking: list[tuple] = []  # (x, y, heading) of each parking space
        self.sidewalk: list[tuple] = []  # (x, y) spots where pedestrians may stand
        self.bins: list[tuple] = []
        self.lamps: list[tuple] = []  # (x, y, heading of the arm, height)

        def clear(x: np.ndarray, y: np.ndarray, margin: float) -> bool:
            d, i = tree.query(np.stack([x, y], axis=1))
            return bool(np.all(d > widths[i] + margin))

        for road, hw in zip(roads, half_widths):
            heading = np.unwrap(np.arctan2(np.gradient(road[:, 1]), np.gradient(road[:, 0])))
            for side in (-1.0, 1.0):
                self._populate_side(rng, road, heading, float(hw), side, clear)
        x0, y0 = pts.min(axis=0) - 3000.0
        x1, y1 = pts.max(axis=0) + 3000.0
        mb.quads.append((np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=np.float64),
                         np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64),
                         np.array([self.ground, self.ground], dtype=np.int32)))
        mb.prisms.extend(self.prisms)
        mb.spheres.extend(self.spheres)
        self._static_mesh = None

    def _populate_side(self, rng, road, heading, hw, side, clear) -> None:
        n = len(road)
        normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1) * side

        def at(s: float, c: float) -> tuple[float, float, float]:
            i = int(np.clip(round(s), 0, n - 1))
            p = road[i] + normal[i] * c
            return float(p[0]), float(p[1]), float(heading[i])

        s = float(rng.uniform(0, 5))
        walk = hw + rng.uniform(2.0, 3.5)  # building line: road edge + sidewalk
        side_street = s + float(rng.uniform(20.0, 90.0))
        street_setback = float(rng.uniform(0.0, 4.0))  # how far this side's buildings stand back, by stretches
        while s < n - 3:  # buildings, lots and parks, by stretches
            if s >= side_street:  # a side street or a driveway: a gap in the frontage
                s += float(rng.uniform(8.0, 14.0))
                side_street = s + float(rng.uniform(25.0, 110.0))
                street_setback = float(rng.uniform(0.0, 4.0))
                continue
            w = float(rng.uniform(7.0, 20.0))
            u = rng.random()
            setback = street_setback + (float(rng.uniform(0.0, 3.0)) if rng.random() < 0.5 else 0.0)
            depth = float(rng.uniform(8.0, 16.0))
            x, y, h = at(s + w / 2, walk + setback + depth / 2)
            corners = [at(s + a, walk + setback + c) for a in (0, w / 2, w) for c in (0, depth)]
            ok = clear(np.array([c[0] for c in corners]), np.array([c[1] for c in corners]), 1.5)
            if ok and u < 0.78:
                height = rng.uniform(25.0, 40.0) if rng.random() < 0.06 else 4.0 + 16.0 * rng.random() ** 1.5
                self.static.add(x, y, h, w - rng.uniform(0.0, 1.5), depth, 0.0, height, _facade_material(self.mb, rng))
            elif ok and u < 0.88:
                wall = self.mb.material(np.array([0.6, 0.58, 0.55]) * rng.uniform(0.7, 1.2), 0.3, P_WALL,
                                        (rng.uniform(0.3, 0.5), rng.uniform(0.6, 1.0), 0, 0))
                x, y, h = at(s + w / 2, walk + 0.2)
                self.static.add(x, y, h, w, 0.3, 0.0, rng.uniform(1.2, 3.0), wall)
            elif ok:  # a small park: a few trees and a hedge
                for _ in range(int(rng.integers(2, 5))):
                    tx, ty, _h = at(s + rng.uniform(0, w), walk + rng.uniform(1.0, depth))
                    self._tree(rng, tx, ty)
            s += w
        if rng.random() < 0.6:  # trees along the curb
            s = float(rng.uniform(2, 8))
            while s < n - 2:
                x, y, _h = at(s, hw + 1.0)
                if clear(np.array([x]), np.array([y]), 0.6):
                    self._tree(rng, x, y)
                s += float(rng.uniform(7.0, 13.0))
        s = float(rng.uniform(2, 15))
        while s < n - 2:  # lamp posts with an arm over the road
            x, y, h = at(s, hw + 0.4)
            if clear(np.array([x]), np.array([y]), 0.2):
                self.lamps.append((x, y, h + math.pi / 2 * (-side), float(rng.uniform(5.0, 8.0))))
            s += float(rng.uniform(18.0, 32.0))
        s = 3.0
        parking = float(rng.uniform(0.3, 1.0)) if rng.random() < 0.75 else 0.0  # share of curb with parking
        while s < n - 3:  # parking spaces along the curb, sidewalk spots, bins
            x, y, h = at(s, hw - 1.1)
            if rng.random() < 0.02:
                parking = float(rng.uniform(0.3, 1.0)) if rng.random() < 0.75 else 0.0
            if rng.random() < parking and clear(np.array([x]), np.array([y]), -1.0 - 0.2):
                # a resident's car stays (most visits); other spaces hold whoever parked there
                self.parking.append((x, y, h, rng.random() < 0.4, int(rng.integers(1 << 30))))
            px, py, _h = at(s + rng.uniform(0, 6), hw + rng.uniform(0.8, 2.5))
            if clear(np.array([px]), np.array([py]), 0.5):
                self.sidewalk.append((px, py))
            if rng.random() < 0.08:
                bx, by, bh = at(s, hw + 0.7)
                if clear(np.array([bx]), np.array([by]), 0.4):
                    self.bins.append((bx, by, bh))
            s += float(rng.uniform(5.8, 6.6))

    def _tree(self, rng, x: float, y: float) -> None:
        trunk = rng.uniform(1.8, 3.2)
        r = rng.uniform(1.2, 2.1)
        self.prisms.append((x, y, 0.0, trunk + 0.5 * r, rng.uniform(0.12, 0.22), self.bark))
        leaf = self.mb.material([rng.uniform(0.1, 0.3), rng.uniform(0.35, 0.6), rng.uniform(0.1, 0.25)], 0.35,
                                P_FOLIAGE)
        self.spheres.append((x, y, trunk + 0.8 * r, r, r * rng.uniform(0.85, 1.15), r * rng.uniform(0.9, 1.4), leaf))

    def changing(self, block: int) -> _Boxes:
        """The objects of one block of frames: parked cars, pedestrians, bins, lamp posts."""
        rng = np.random.default_rng([self.seed, 0xC4A5, int(block)])
        boxes = _Boxes()
        for x, y, h, resident, car_seed in self.parking:
            present = rng.random() < (0.85 if resident else 0.4)
            car = np.random.default_rng([self.seed, car_seed]) if resident else rng  # a resident: the same car
            if present:
                length, width = car.uniform(3.8, 4.8), car.uniform(1.7, 1.9)
                top = car.uniform(0.95, 1.15)
                dx = rng.uniform(-0.6, 0.6)
                cx, cy = x + dx * math.cos(h), y + dx * math.sin(h)
                boxes.add(cx, cy, h, length, width, 0.25, top, self.car_mats[int(car.integers(len(self.car_mats)))])
                boxes.add(cx, cy, h, length * 0.55, width * 0.9, top, top + car.uniform(0.45, 0.6), self.glass)
        for x, y in self.sidewalk:
            if rng.random() < 0.12:  # a pedestrian
                boxes.add(x + rng.normal(0, 0.3), y + rng.normal(0, 0.3), rng.uniform(0, 2 * math.pi),
                          0.45, 0.3, 0.0, rng.uniform(1.5, 1.9), self.person_mats[int(rng.integers(4))])
        for x, y, h in self.bins:
            if rng.random() < 0.8:  # sometimes taken away
                boxes.add(x + rng.normal(0, 0.5), y + rng.normal(0, 0.5), h + rng.normal(0, 0.3), 0.7, 0.6, 0.0,
                          1.1, self.bin_mat)
        moved = np.random.default_rng([self.seed, 0x1A4B]).random(len(self.lamps)) < 0.1  # the same few poles
        for (x, y, h, height), m in zip(self.lamps, moved):
            if m:
                x, y = x + rng.normal(0, 0.8) * math.cos(h), y + rng.normal(0, 0.8) * math.sin(h)
            boxes.add(x, y, 0.0, 0.2, 0.2, 0.0, height, self.metal)
            arm = 1.4
            boxes.add(x + 0.5 * arm * math.cos(h), y + 0.5 * arm * math.sin(h), h, arm, 0.12, height - 0.15, height,
                      self.metal)
        return boxes

    def world(self, block: int) -> World:
        """The town as it looks during one block of frames (a ray-casting scene of its own)."""
        import open3d as o3d

        if self._static_mesh is None:
            sv, st, so = self.mb.build()
            bv, bt, bo = self.static.mesh()
            self._static_mesh = (np.concatenate([sv, bv]).astype(np.float32),
                                 np.concatenate([st, bt + len(sv)]).astype(np.uint32), np.concatenate([so, bo]))
        sv, st, so = self._static_mesh
        dv, dt, do = self.changing(block).mesh()
        verts = np.concatenate([sv, dv.astype(np.float32)])
        tris = np.concatenate([st, (dt + len(sv)).astype(np.uint32)])
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(tris))
        mb = self.mb
        return World(seed=self.seed, extent_m=1e6, street_xs=np.array([-1e7, 1e7]), street_ys=np.array([-1e7, 1e7]),
                     half_width_x=np.zeros(2), half_width_y=np.zeros(2), scene=scene,
                     triangle_object=np.concatenate([so, do]).astype(np.int32), object_color=np.asarray(mb.colors),
                     object_reflectivity=np.asarray(mb.refl), object_pattern=np.asarray(mb.patterns, dtype=np.int32),
                     object_params=np.asarray(mb.params))
