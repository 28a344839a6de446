"""Rendering: procedural shading of ray hits and the two sensors (360 deg LiDAR, equirectangular panorama)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from schemas.errors import PipelineError
from stages.sim.world import (P_BANDS, P_BARK, P_BRICKS, P_CAR, P_FOLIAGE, P_GLASS, P_GROUND, P_POLE,
    P_SIDEWALK, P_WALL, P_WINDOWS, WORLD_MARGIN_M, World)

_SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
_HAZE = np.array([0.78, 0.83, 0.9])


@dataclass(frozen=True)
class Lighting:
    """What changes in a panorama between visits of the same street besides the objects: the sun (and the
    shadows it casts), the camera's exposure and its white balance. None in render_panorama = the fixed
    light of the plain simulator (no shadows)."""

    sun_azimuth_rad: float = math.atan2(0.3, 0.45)
    sun_elevation_rad: float = math.asin(0.84 / math.sqrt(0.45 ** 2 + 0.3 ** 2 + 0.84 ** 2))
    exposure: float = 1.0  # gain on the linear image
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-channel gain (R, G, B)
    shadows: bool = True

    @property
    def sun(self) -> np.ndarray:
        ce = math.cos(self.sun_elevation_rad)
        return np.array([ce * math.cos(self.sun_azimuth_rad), ce * math.sin(self.sun_azimuth_rad),
                         math.sin(self.sun_elevation_rad)])


def random_lighting(rng: np.random.Generator) -> Lighting:
    """A visit's light: sun anywhere in azimuth, 15-65 deg high; exposure 0.6-1.5x; white balance +-12 %."""
    return Lighting(sun_azimuth_rad=float(rng.uniform(-math.pi, math.pi)),
                    sun_elevation_rad=math.radians(float(rng.uniform(15.0, 65.0))),
                    exposure=float(np.exp(rng.uniform(math.log(0.6), math.log(1.5)))),
                    white_balance=tuple(float(v) for v in rng.uniform(0.88, 1.12, 3)), shadows=True)

# ---------------------------------------------------------------------------------------------------
# Deterministic hash noise (integer lattice -> [0, 1)); world-anchored so a yawed sensor sees the same texture

_M32 = np.uint64(0xFFFFFFFF)


def _hash3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, salt: int) -> np.ndarray:
    h = (ix.astype(np.uint64) * np.uint64(0x9E3779B1)) ^ (iy.astype(np.uint64) * np.uint64(0x85EBCA77))
    h = (h ^ (iz.astype(np.uint64) * np.uint64(0xC2B2AE3D)) ^ np.uint64(salt & 0xFFFFFFFF)) & _M32
    h ^= h >> np.uint64(15)
    h = (h * np.uint64(0x2C1B3C6D)) & _M32
    h ^= h >> np.uint64(12)
    h = (h * np.uint64(0x297A2D39)) & _M32
    h ^= h >> np.uint64(15)
    return h.astype(np.float64) * (1.0 / 4294967296.0)


def _cell(p: np.ndarray, scale: float, salt: int) -> np.ndarray:
    """Blocky value noise: one random value per lattice cell of size `scale` (p: (K, 3))."""
    i = np.floor(p / scale).astype(np.int64)
    return _hash3(i[:, 0], i[:, 1], i[:, 2], salt)


def _cell2(a: np.ndarray, b: np.ndarray, salt: int) -> np.ndarray:
    ia, ib = np.floor(a).astype(np.int64), np.floor(b).astype(np.int64)
    return _hash3(ia, ib, np.zeros_like(ia), salt)


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)



# ---------------------------------------------------------------------------------------------------
# Shading: albedo from per-object colour and a procedural pattern of the world hit point

def _windows(s: np.ndarray, z: np.ndarray, prm: np.ndarray, salt: int) -> tuple[np.ndarray, np.ndarray]:
    """Mask of window panes on a facade and a per-window brightness (lights on / reflections)."""
    pitch, floor_h, frac_w, phase = prm[:, 0], prm[:, 1], prm[:, 2], prm[:, 3]
    col, lvl = (s + phase) / pitch, z / floor_h
    u, v = _frac(col), _frac(lvl)
    mask = (np.abs(u - 0.5) < frac_w / 2) & (v > 0.3) & (v < 0.82) & (lvl > 0.9)
    shop = (lvl < 0.9) & (np.abs(u - 0.5) < 0.42) & (v > 0.12) & (v < 0.75)  # wide ground-floor windows
    return mask | shop, _cell2(col, lvl, salt)


def _albedo(world: World, obj: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(K,) object ids, (K,3) world hit points, (K,3) normals -> (K,3) albedo in [0, 1]."""
    salt = world.seed * 7919 + 17
    base = world.object_color[obj]
    prm = world.object_params[obj]
    pat = world.object_pattern[obj]
    out = base.copy()
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    # horizontal coordinate on a vertical face (boxes are axis aligned)
    s = np.where(np.abs(n[:, 0]) >= np.abs(n[:, 1]), y, x)

    def grain(m: np.ndarray) -> np.ndarray:  # fine surface grain of facades and poles
        return (0.85 + 0.25 * _cell(p[m], 0.35, salt + 1) + 0.1 * _cell(p[m], 0.11, salt + 2))[:, None]

    m = pat == P_GROUND
    if m.any():
        out[m] = _ground_albedo(world, p[m], salt)
    m = pat == P_SIDEWALK
    if m.any():
        tile = prm[m, 0:1]
        tu, tv = x[m, None] / tile, y[m, None] / tile
        joint = (_frac(tu) < 0.07) | (_frac(tv) < 0.07)
        tone = 0.8 + 0.3 * _cell2(tu[:, 0], tv[:, 0], salt + 3)[:, None]
        curb = np.abs(n[m, 2:3]) < 0.5
        val = np.where(joint, 0.55, tone) * base[m]
        out[m] = np.where(curb, np.array([0.75, 0.74, 0.72]) * (0.8 + 0.2 * _frac(z[m, None] * 13)), val)
    for pid in (P_WINDOWS, P_BRICKS, P_BANDS):
        m = pat == pid
        if not m.any():
            continue
        sm, zm, pm = s[m], z[m], prm[m]
        col = base[m] * grain(m)
        if pid == P_BRICKS:
            row = zm / 0.45
            off = np.where(np.floor(row).astype(np.int64) % 2 == 0, 0.0, 0.45)
            brick = (sm + off) / 0.9
            mortar = (_frac(row) < 0.12) | (_frac(brick) < 0.07)
            tone = 0.75 + 0.45 * _cell2(brick, row, salt + 4)
            col = np.where(mortar[:, None], np.array([0.78, 0.76, 0.72]), col * tone[:, None])
        if pid == P_BANDS:
            ribbon = (_frac(zm / pm[:, 1]) > 0.35) & (_frac(zm / pm[:, 1]) < 0.8)
            mullion = _frac(sm / 1.5) < 0.08
            glass = np.array([0.15, 0.22, 0.3]) + 0.3 * _cell2(sm / 1.5, zm / pm[:, 1], salt + 5)[:, None]
            col = np.where((ribbon & ~mullion)[:, None], glass, col)
        else:
            win, lit = _windows(sm, zm, pm, salt + 6)
            pane = np.where((lit > 0.85)[:, None], np.array([0.95, 0.85, 0.5]),
                            np.array([0.1, 0.13, 0.18]) + 0.35 * lit[:, None] * np.array([0.6, 0.7, 0.8]))
            col = np.where(win[:, None], pane, col)
        roof = n[m, 2] > 0.7
        roof_col = np.array([0.35, 0.33, 0.32]) * (0.7 + 0.6 * _cell(p[m], 0.8, salt + 7))[:, None]
        out[m] = np.where(roof[:, None], roof_col, col)
    m = pat == P_FOLIAGE
    if m.any():
        leaves = _cell(p[m], 0.3, salt + 8) * (0.7 + 0.5 * _cell(p[m], 0.12, salt + 9))
        out[m] = base[m] * (0.45 + 0.9 * leaves)[:, None]
    m = pat == P_BARK
    if m.any():
        out[m] = base[m] * (0.6 + 0.6 * _cell(p[m] * np.array([1.0, 1.0, 0.3]), 0.1, salt + 10))[:, None]
    m = pat == P_POLE
    if m.any():
        band = _frac(z[m] / 1.2) < 0.12
        out[m] = base[m] * np.where(band, 0.5, 1.0)[:, None] * grain(m)
    m = pat == P_CAR
    if m.any():
        out[m] = base[m] * (0.9 + 0.15 * _cell(p[m], 0.5, salt + 11))[:, None]
    m = pat == P_GLASS
    if m.any():
        out[m] = base[m] + 0.25 * _cell(p[m], 0.3, salt + 12)[:, None]
    m = pat == P_WALL
    if m.any():
        bh, bw = prm[m, 0], prm[m, 1]
        row = z[m] / bh
        joint = (_frac(row) < 0.1) | (_frac((s[m] + 0.5 * np.floor(row)) / bw) < 0.06)
        tone = 0.7 + 0.4 * _cell2(s[m] / bw, row, salt + 13)
        graffiti = _cell(p[m], 1.3, salt + 14) > 0.85
        spray = np.stack([_cell(p[m], 1.3, salt + k) for k in (15, 16, 17)], axis=1)
        col = base[m] * tone[:, None]
        col = np.where(graffiti[:, None], spray, col)
        out[m] = np.where(joint[:, None], base[m] * 0.55, col)
    return np.clip(out, 0.0, 1.0)


def _ground_albedo(world: World, p: np.ndarray, salt: int) -> np.ndarray:
    x, y = p[:, 0], p[:, 1]
    val = 0.22 + 0.08 * _cell(p, 0.25, salt + 20) + 0.05 * _cell(p, 0.07, salt + 21)
    col = np.repeat(val[:, None], 3, axis=1)
    xs, ys, hwx, hwy = world.street_xs, world.street_ys, world.half_width_x, world.half_width_y
    ix = np.clip(np.searchsorted(xs, x), 1, len(xs) - 1)
    ix = np.where(np.abs(x - xs[ix - 1]) < np.abs(x - xs[ix]), ix - 1, ix)
    iy = np.clip(np.searchsorted(ys, y), 1, len(ys) - 1)
    iy = np.where(np.abs(y - ys[iy - 1]) < np.abs(y - ys[iy]), iy - 1, iy)
    dx, dy = x - xs[ix], y - ys[iy]
    in_ns = np.abs(dx) < hwx[ix]  # on a north-south road
    in_ew = np.abs(dy) < hwy[iy]
    inside = (np.abs(x) < world.extent_m / 2 + 1) & (np.abs(y) < world.extent_m / 2 + 1)
    # dashed centre lines, not inside intersections
    dash_ns = in_ns & ~in_ew & (np.abs(dx) < 0.08) & (_frac(y / 6.0) < 0.5)
    dash_ew = in_ew & ~in_ns & (np.abs(dy) < 0.08) & (_frac(x / 6.0) < 0.5)
    # zebra crossings just outside each intersection
    gap_y, gap_x = np.abs(dy) - hwy[iy], np.abs(dx) - hwx[ix]
    zebra_ns = in_ns & (gap_y > 1.0) & (gap_y < 3.5) & (np.abs(dx) < hwx[ix] - 0.6) & (_frac(x / 1.0) < 0.5)
    zebra_ew = in_ew & (gap_x > 1.0) & (gap_x < 3.5) & (np.abs(dy) < hwy[iy] - 0.6) & (_frac(y / 1.0) < 0.5)
    paint = inside & (dash_ns | dash_ew | zebra_ns | zebra_ew)
    col[paint] = 0.85
    # beyond the town: grass-ish fields
    outside = ~((np.abs(x) < world.extent_m / 2 + WORLD_MARGIN_M) & (np.abs(y) < world.extent_m / 2 + WORLD_MARGIN_M))
    col[outside] = np.array([0.3, 0.42, 0.22]) * (0.8 + 0.3 * _cell(p[outside], 2.0, salt + 22))[:, None]
    return col


def _cast(world: World, origin: np.ndarray, dirs_world: np.ndarray) -> dict:
    import open3d as o3d

    rays = np.empty((dirs_world.shape[0], 6), dtype=np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = dirs_world
    ans = world.scene.cast_rays(o3d.core.Tensor(rays))
    return {k: ans[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_normals")}


def _cast_from(world: World, origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(K,) bool: does a ray from each origin along one direction hit anything?"""
    return np.isfinite(_cast(world, origins, np.broadcast_to(direction, origins.shape))["t_hit"])


# ---------------------------------------------------------------------------------------------------
# Sensors

@lru_cache(maxsize=8)
def _panorama_directions(height: int, width: int, vertical_fov_rad: float) -> np.ndarray:
    u, v = np.arange(width), np.arange(height)
    az = np.pi - 2.0 * np.pi * (u + 0.5) / width  # u = W/2 looks forward, azimuth grows to the left
    el = (0.5 - (v + 0.5) / height) * vertical_fov_rad  # top row looks up
    az_g, el_g = np.meshgrid(az, el)
    d = np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g), np.sin(el_g)], axis=-1).reshape(-1, 3)
    d.setflags(write=False)
    return d


@lru_cache(maxsize=8)
def _lidar_directions(beams: int, azimuth_steps: int, el_min_deg: float, el_max_deg: float) -> np.ndarray:
    el = np.deg2rad(np.linspace(el_max_deg, el_min_deg, beams))
    az = 2.0 * np.pi * np.arange(azimuth_steps) / azimuth_steps
    el_g, az_g = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g), np.sin(el_g)], axis=-1).reshape(-1, 3)
    d.setflags(write=False)
    return d


def _rotate(directions: np.ndarray, R: np.ndarray) -> np.ndarray:
    # einsum, not `@`: OpenBLAS threads fight open3d's ray-casting threads (a 65k x 3 matmul took ~100 ms)
    return np.einsum("nj,ij->ni", directions, R)


def _check_pose(pose4x4) -> np.ndarray:
    pose = np.asarray(pose4x4, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise PipelineError(f"pose must be a finite 4x4 matrix, got shape {pose.shape}", where="pose")
    return pose


def render_lidar(world: World, pose4x4, *, beams: int = 32, azimuth_steps: int = 720,
                 elevation_deg: tuple[float, float] = (-25.0, 3.0), max_range_m: float = 80.0,
                 range_noise_m: float = 0.02, dropout: float = 0.05, seed: int = 0,
                 beam_elevation_error_deg=None, beam_range_bias_m=None) -> np.ndarray:
    """A 360 deg multi-beam scan from the sensor pose: (M, 4) float32 (x, y, z, intensity), sensor frame.

    Misses (sky) and returns beyond max_range_m give no point; `dropout` of the returns are dropped at
    random; ranges get Gaussian noise. Noise is a function of `seed` only (pass a per-frame seed).
    Beam miscalibration (per beam, top beam first): the ray really leaves `beam_elevation_error_deg` off
    its nominal elevation and its range reads `beam_range_bias_m` long, while the point is reported
    along the nominal direction."""
    pose = _check_pose(pose4x4)
    d_sensor = _lidar_directions(int(beams), int(azimuth_steps), float(elevation_deg[0]), float(elevation_deg[1]))
    d_true = d_sensor
    if beam_elevation_error_deg is not None:
        el = np.deg2rad(np.linspace(elevation_deg[1], elevation_deg[0], int(beams))
                        + np.asarray(beam_elevation_error_deg, dtype=np.float64))
        az = 2.0 * np.pi * np.arange(int(azimuth_steps)) / int(azimuth_steps)
        el_g, az_g = np.meshgrid(el, az, indexing="ij")
        d_true = np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g), np.sin(el_g)],
                          axis=-1).reshape(-1, 3)
    R, origin = pose[:3, :3], pose[:3, 3]
    d_world = _rotate(d_true, R)
    hit = _cast(world, origin, d_world)
    t = hit["t_hit"].astype(np.float64)
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x1DA2])
    keep = np.isfinite(t) & (t <= max_range_m) & (rng.random(t.shape[0]) >= dropout)
    idx = np.flatnonzero(keep)
    t_k = t[idx]
    normals = hit["primitive_normals"][idx].astype(np.float64)
    obj = world.triangle_object[hit["primitive_ids"][idx]]
    p_world = origin + d_world[idx] * t_k[:, None]
    albedo = _albedo(world, obj, p_world, normals)
    cos_inc = np.abs(np.sum(normals * d_world[idx], axis=1))
    lum = 0.3 * albedo[:, 0] + 0.59 * albedo[:, 1] + 0.11 * albedo[:, 2]
    intensity = world.object_reflectivity[obj] * (0.4 + 0.6 * lum) * (0.35 + 0.65 * cos_inc)
    intensity = np.clip(intensity + rng.normal(0.0, 0.01, idx.size), 0.0, 1.0)
    r_noisy = t_k + rng.normal(0.0, range_noise_m, idx.size)
    if beam_range_bias_m is not None:
        r_noisy = r_noisy + np.asarray(beam_range_bias_m, dtype=np.float64)[idx // int(azimuth_steps)]
    out = np.empty((idx.size, 4), dtype=np.float32)
    out[:, :3] = d_sensor[idx] * r_noisy[:, None]
    out[:, 3] = intensity
    return out


def render_panorama(world: World, pose4x4, height: int = 128, width: int = 512,
                    vertical_fov_deg: float = 180.0, lighting: Lighting | None = None) -> np.ndarray:
    """Equirectangular RGB panorama (height, width, 3) uint8 from the sensor pose.

    Column u looks at azimuth pi - 2*pi*(u+0.5)/W (u = W/2 forward, azimuth to the left); row v at
    elevation (0.5 - (v+0.5)/H) * vertical_fov. Lambert shading, distance haze, a sky gradient; with
    `lighting`, that sun (cast shadows by a second ray from each hit towards it), exposure and white
    balance."""
    pose = _check_pose(pose4x4)
    height, width = int(height), int(width)
    if height < 2 or width < 4:
        raise PipelineError(f"panorama size {height}x{width} is too small", where="panorama size")
    d_sensor = _panorama_directions(height, width, math.radians(float(vertical_fov_deg)))
    R, origin = pose[:3, :3], pose[:3, 3]
    d_world = _rotate(d_sensor, R)
    hit = _cast(world, origin, d_world)
    t = hit["t_hit"].astype(np.float64)
    valid = np.isfinite(t)

    # sky: a plain gradient with elevation (no clouds: identical sky features everywhere would
    # make distinct places match)
    dz = np.clip(d_world[:, 2], -1.0, 1.0)
    g = np.sqrt(np.clip(dz, 0.0, 1.0))[:, None]
    color = np.array([0.86, 0.9, 0.95]) + g * np.array([-0.56, -0.4, -0.1])

    idx = np.flatnonzero(valid)
    if idx.size:
        dv = d_world[idx]
        normals = hit["primitive_normals"][idx].astype(np.float64)
        normals *= np.where(np.sum(normals * dv, axis=1) > 0, -1.0, 1.0)[:, None]  # face the viewer
        obj = world.triangle_object[hit["primitive_ids"][idx]]
        p = origin + dv * t[idx, None]
        albedo = _albedo(world, obj, p, normals)
        sun = _SUN if lighting is None else lighting.sun
        direct = np.clip(np.einsum("nj,j->n", normals, sun), 0.0, None)
        if lighting is not None and lighting.shadows:
            lit = np.flatnonzero(direct > 0)
            if lit.size:  # a hit whose ray towards the sun hits something lies in shadow
                blocked = _cast_from(world, p[lit] + normals[lit] * 0.05, sun)
                direct[lit[blocked]] = 0.0
        shade = 0.34 + 0.1 * normals[:, 2] + 0.6 * direct
        haze = (1.0 - np.exp(-t[idx] / 260.0))[:, None]
        color[idx] = (albedo * shade[:, None]) * (1 - haze) + _HAZE * haze
    if lighting is not None:
        color = color * lighting.exposure * np.asarray(lighting.white_balance)
    img = np.clip(np.rint(color * 255.0), 0, 255).astype(np.uint8)
    return img.reshape(height, width, 3)
