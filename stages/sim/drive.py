"""Driving: an exploration walk on the street grid, then replays of earlier stretches in both directions."""
from __future__ import annotations

import heapq
import math

import numpy as np

from schemas.errors import PipelineError
from stages.sim.world import SENSOR_HEIGHT_M, World

# ---------------------------------------------------------------------------------------------------
# Route planning on the street grid

class _Grid:
    def __init__(self, xs: np.ndarray, ys: np.ndarray) -> None:
        self.xs, self.ys = xs, ys
        self.nx, self.ny = len(xs), len(ys)
        self.nbrs: list[list[int]] = []
        for c in range(self.nx):
            for r in range(self.ny):
                nb = [(c + dc) * self.ny + (r + dr) for dc, dr in ((1, 0), (-1, 0), (0, 1), (0, -1))
                      if 0 <= c + dc < self.nx and 0 <= r + dr < self.ny]
                self.nbrs.append(nb)

    def pos(self, node: int) -> np.ndarray:
        return np.array([self.xs[node // self.ny], self.ys[node % self.ny]])

    def length(self, a: int, b: int) -> float:
        return float(np.abs(self.pos(a) - self.pos(b)).sum())

    def route_length(self, nodes: list[int]) -> float:
        return sum(self.length(a, b) for a, b in zip(nodes[:-1], nodes[1:]))

    def transit_costs(self, node: int, prev: int, explored: set, uturn_penalty: float) -> tuple[dict, dict]:
        """Dijkstra over (node, came_from) states; a U-turn (turning on the spot) costs uturn_penalty
        metres extra, so only short drives in a small town use them. Explored streets are cheaper,
        so transits mostly revisit (a revisit is what we want after the exploration)."""
        start = (node, prev)
        dist, parent = {start: 0.0}, {start: None}
        heap = [(0.0, node, prev)]
        while heap:
            d, a, pa = heapq.heappop(heap)
            if d > dist[(a, pa)]:
                continue
            for b in self.nbrs[a]:
                w = self.length(a, b) * (0.7 if frozenset((a, b)) in explored else 1.0)
                if b == pa:
                    w += uturn_penalty
                st = (b, a)
                if d + w < dist.get(st, math.inf):
                    dist[st], parent[st] = d + w, (a, pa)
                    heapq.heappush(heap, (d + w, b, a))
        return dist, parent

    @staticmethod
    def unwind(parent: dict, state: tuple) -> list[int]:
        nodes = []
        while parent[state] is not None:
            nodes.append(state[0])
            state = parent[state]
        return nodes[::-1]


def _plan_route(grid: _Grid, total_m: float, explore_m: float, rng: np.random.Generator) -> list[int]:
    node = int(rng.integers(grid.nx * grid.ny))
    route = [node, int(rng.choice(grid.nbrs[node]))]
    explored = {frozenset(route)}
    uturn_penalty = 0.25 * total_m  # a block loop is cheaper in any town big enough for it
    length = grid.length(*route)
    # 1) explore: prefer streets not driven yet, mildly prefer going straight
    while length < explore_m:
        cur, prev = route[-1], route[-2]
        fresh = [b for b in grid.nbrs[cur] if b != prev and frozenset((cur, b)) not in explored]
        if fresh:
            heading = grid.pos(cur) - grid.pos(prev)
            w = np.array([2.0 if np.dot(grid.pos(b) - grid.pos(cur), heading) > 0 else 1.0 for b in fresh])
            step = [int(fresh[rng.choice(len(fresh), p=w / w.sum())])]
        else:  # boxed in by driven streets: shortest transit to the nearest undriven street
            dist, parent = grid.transit_costs(cur, prev, explored, uturn_penalty)
            targets = [(d, st) for st, d in dist.items()
                       if any(b != st[1] and frozenset((st[0], b)) not in explored for b in grid.nbrs[st[0]])]
            if not targets:
                break  # the whole town is driven; go on revisiting
            step = grid.unwind(parent, min(targets)[1])
        for b in step:
            explored.add(frozenset((route[-1], b)))
            length += grid.length(route[-1], b)
            route.append(b)
    explore_route = list(route)
    # 2) revisit: replay stretches of the exploration, alternately reversed and in the same direction
    k = 0
    while length < total_m:
        cur, prev = route[-1], route[-2]
        dist, parent = grid.transit_costs(cur, prev, explored, uturn_penalty)
        reverse = k % 2 == 0
        k += 1
        run_m = float(np.clip(rng.uniform(0.06, 0.15) * total_m, 20.0, 180.0))
        runs = []
        for i0 in range(len(explore_route) - 1):
            # replay about run_m metres (whole streets), shorter for short drives
            i1 = i0 + 1
            while i1 < len(explore_route) - 1 and grid.route_length(explore_route[i0:i1 + 1]) < run_m:
                i1 += 1
            run = explore_route[i0:i1 + 1]
            if reverse:
                run = run[::-1]
            arrivals = [dist[st] for st in dist if st[0] == run[0] and st[1] != run[1]]
            if arrivals:
                runs.append((min(arrivals), i0, run))
        if not runs:
            break
        best = min(r[0] for r in runs)
        near = [r for r in runs if r[0] <= best + min(40.0, 0.1 * total_m)]
        _, _, run = near[int(rng.integers(len(near)))]
        goal = min((d, st) for st, d in dist.items() if st[0] == run[0] and st[1] != run[1])[1]
        for b in grid.unwind(parent, goal) + run[1:]:
            explored.add(frozenset((route[-1], b)))
            length += grid.length(route[-1], b)
            route.append(b)
    return route


def _smooth_noise(rng: np.random.Generator, n: int, knot_every: int, sigma: float) -> np.ndarray:
    """Piecewise-constant random knots, Gaussian-smoothed: a slowly varying zero-mean signal in ~[-1, 1]."""
    from scipy.ndimage import gaussian_filter1d

    knots = rng.uniform(-1.0, 1.0, n // knot_every + 2)
    sig = np.repeat(knots, knot_every)[:n]
    return gaussian_filter1d(sig, sigma, mode="nearest")


def simulate_trajectory(world: World, n_frames: int, seed: int, *, explore_fraction: float = 0.45,
                        frame_spacing_m: float = 1.0, sensor_height_m: float = SENSOR_HEIGHT_M) -> np.ndarray:
    """(n_frames, 4, 4) float64 sensor-to-world poses of a drive through `world` that revisits places."""
    from scipy.ndimage import gaussian_filter1d

    n_frames = int(n_frames)
    if n_frames < 2:
        raise PipelineError(f"need at least 2 frames, got {n_frames}", where="n_frames")
    rng = np.random.default_rng([int(seed), 0x7AB1])
    grid = _Grid(world.street_xs, world.street_ys)
    need_m = n_frames * frame_spacing_m * 1.15 + 40.0
    route = _plan_route(grid, need_m, explore_fraction * n_frames * frame_spacing_m, rng)

    step = 0.05  # dense polyline resolution (m)
    pts, seg_id = [], []
    for k in range(len(route) - 1):
        a, b = grid.pos(route[k]), grid.pos(route[k + 1])
        m = max(1, int(round(np.abs(b - a).sum() / step)))
        f = np.arange(m)[:, None] / m
        pts.append(a + f * (b - a))
        seg_id.append(np.full(m, k))
    pts.append(grid.pos(route[-1])[None])
    seg_id.append(np.array([len(route) - 2]))
    dense, seg_id = np.concatenate(pts), np.concatenate(seg_id)
    # rounded corners: Gaussian smoothing along the path (sigma 3 m)
    smooth = gaussian_filter1d(dense, 3.0 / step, axis=0, mode="nearest")
    tangent = np.gradient(smooth, axis=0)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    # each street traversal keeps its own lateral offset (0.3-1 m either side), changing smoothly
    n_seg = len(route) - 1
    offsets = rng.uniform(0.3, 1.0, n_seg) * rng.choice([-1.0, 1.0], n_seg)
    lateral = gaussian_filter1d(offsets[seg_id], 4.0 / step, mode="nearest")
    path = smooth + lateral[:, None] * np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    yaw_jitter = np.deg2rad(3.0) * _smooth_noise(rng, dense.shape[0], int(8.0 / step), 3.0 / step) * 2.5
    # frames at ~1 m (0.8-1.2) of arc length along the driven (offset) path
    arclen = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    spacing = frame_spacing_m * np.clip(1.0 + 0.2 * _smooth_noise(rng, n_frames, 10, 4.0), 0.8, 1.2)
    s_frames = np.concatenate([[0.0], np.cumsum(spacing[:-1])])
    if s_frames[-1] > arclen[-1]:  # cannot happen with the planner's margin unless the town ran out
        s_frames *= arclen[-1] / s_frames[-1]
    keep = np.concatenate([[True], np.diff(arclen) > 1e-9])  # strictly increasing abscissa for interp
    al = arclen[keep]
    x, y = np.interp(s_frames, al, path[keep, 0]), np.interp(s_frames, al, path[keep, 1])
    hd, yj = np.interp(s_frames, al, heading[keep]), np.interp(s_frames, al, yaw_jitter[keep])
    yaw = hd + yj + rng.normal(0.0, np.deg2rad(0.3), n_frames)
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = x, y, sensor_height_m
    return poses
