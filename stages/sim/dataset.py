"""Writes a simulated sequence as a generic dataset folder (dataset.toml, scans/ or images/, poses, timestamps)."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from schemas.errors import DatasetError, PipelineError
from stages.sim.drive import simulate_trajectory
from stages.sim.render import random_lighting, render_lidar, render_panorama
from stages.sim.world import FRAME_PERIOD_S, SENSOR_HEIGHT_M, build_world, world_extent_for

# ---------------------------------------------------------------------------------------------------
# Dataset writer

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    text = str(v).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'


def _toml(tables: dict) -> str:
    lines = []
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    return "\n".join(lines)


def simulate_dataset(out_dir: Path, modality: str, n_frames: int, seed: int, *, lidar_beams: int = 32,
                     lidar_azimuth_steps: int = 720, panorama_height: int = 128, panorama_width: int = 512,
                     progress: Callable | None = None) -> Path:
    """Write a simulated drive as a dataset folder (generic layout) and return out_dir."""
    out_dir = Path(out_dir)
    if modality not in ("lidar", "panorama"):
        raise PipelineError(f"unknown modality {modality!r}; expected 'lidar' or 'panorama'", where="modality")
    if not isinstance(n_frames, (int, np.integer)) or n_frames < 2:
        raise PipelineError(f"n_frames must be an integer >= 2, got {n_frames!r}", where="n_frames")
    if modality == "lidar" and (lidar_beams < 1 or lidar_azimuth_steps < 4):
        raise PipelineError("lidar_beams must be >= 1 and lidar_azimuth_steps >= 4", where="lidar")
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise DatasetError("output folder exists and is not empty; refusing to overwrite", where=out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(f"cannot create output folder: {exc.strerror or exc}", where=out_dir) from exc

    extent = world_extent_for(int(n_frames))
    world = build_world(seed, extent)
    poses = simulate_trajectory(world, int(n_frames), seed)
    el_range = (-25.0, 3.0)
    sensor = {"simulated": True, "seed": int(seed), "world_extent_m": extent, "frame_spacing_m": 1.0,
              "sensor_height_m": SENSOR_HEIGHT_M}
    if modality == "lidar":
        sensor.update(type="multi-beam lidar", beams=int(lidar_beams), azimuth_steps=int(lidar_azimuth_steps),
                      fov_horizontal_deg=360.0, fov_vertical_deg=list(el_range), max_range_m=80.0,
                      range_noise_m=0.02, dropout=0.05)
    else:
        sensor.update(type="equirectangular panorama", resolution=[int(panorama_height), int(panorama_width)],
                      fov_horizontal_deg=360.0, fov_vertical_deg=180.0)
    toml = _toml({"dataset": {"name": f"sim-{modality}-seed{int(seed)}-n{int(n_frames)}", "modality": modality},
                  "sensor": sensor})
    try:
        (out_dir / "dataset.toml").write_text(toml)
        with open(out_dir / "poses.txt", "w") as fh:
            for P in poses:
                fh.write(" ".join(f"{v:.9e}" for v in P[:3, :].reshape(-1)) + "\n")
        with open(out_dir / "timestamps.txt", "w") as fh:
            fh.writelines(f"{i * FRAME_PERIOD_S:.6f}\n" for i in range(int(n_frames)))
        frames = range(int(n_frames))
        if progress is not None:
            frames = progress(frames, total=int(n_frames), desc=f"simulate {modality}")
        if modality == "lidar":
            folder = out_dir / "scans"
            folder.mkdir()
            for i in frames:
                pts = render_lidar(world, poses[i], beams=lidar_beams, azimuth_steps=lidar_azimuth_steps,
                                   elevation_deg=el_range, seed=int(seed) * 1_000_003 + i)
                pts.astype("<f4").tofile(folder / f"{i:06d}.bin")
        else:
            folder = out_dir / "images"
            folder.mkdir()
            for i in frames:
                _write_png(folder / f"{i:06d}.png", render_panorama(world, poses[i], panorama_height, panorama_width))
    except OSError as exc:
        raise DatasetError(f"cannot write the dataset: {exc.strerror or exc}", where=getattr(exc, "filename", None)
                           or out_dir) from exc
    return out_dir


ROUTE_BLOCK_FRAMES = 120  # frames sharing one state of the changing objects (a visit ~ one block)


def simulate_route_dataset(out_dir: Path, route: str, n_frames: int, seed: int, *, trajectory: Path | None = None,
                           modality: str = "lidar", lidar_beams: int = 32, lidar_azimuth_steps: int = 720,
                           panorama_height: int = 128, panorama_width: int = 512,
                           progress: Callable | None = None) -> Path:
    """A simulated drive that looks like a real one, as a dataset folder (generic layout).

    route = "kitti": along the KITTI trajectory file `trajectory` (resampled to n_frames); "reverse": out and
    back on the other lane (every revisit in the opposite direction). The town is built around the route;
    between blocks of ROUTE_BLOCK_FRAMES frames parked cars, pedestrians, bins and a few lamp posts change.
    LiDAR: ranges get 3 cm noise, and each beam a small fixed miscalibration (elevation 0.1 deg, range 2 cm
    rms). Panoramas: each block also has its own light (sun angle and cast shadows, exposure, white
    balance; render.random_lighting), so a revisit differs from the first visit as streets do by day."""

    from stages.sim.street import StreetTown
    from stages.sim.track import kitti_route, reverse_route

    out_dir = Path(out_dir)
    if route == "kitti":
        if trajectory is None:
            raise PipelineError("route 'kitti' needs a trajectory file", where="trajectory")
        plan = kitti_route(Path(trajectory), int(n_frames), seed)
    elif route == "reverse":
        plan = reverse_route(int(n_frames), seed)
    else:
        raise PipelineError(f"unknown route {route!r}; expected 'kitti' or 'reverse'", where="route")
    if modality not in ("lidar", "panorama"):
        raise PipelineError(f"unknown modality {modality!r}; expected 'lidar' or 'panorama'", where="modality")
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise DatasetError("output folder exists and is not empty; refusing to overwrite", where=out_dir)
    folder = out_dir / ("scans" if modality == "lidar" else "images")
    folder.mkdir(parents=True, exist_ok=True)
    town = StreetTown(plan.roads, plan.half_widths, seed)
    rng = np.random.default_rng([int(seed), 0xBEA4])
    el_error = rng.normal(0.0, 0.1, int(lidar_beams))
    range_bias = rng.normal(0.0, 0.02, int(lidar_beams))
    el_range = (-25.0, 3.0)
    name = (f"sim-{route}{'-' + Path(trajectory).stem if trajectory else ''}{'-panorama' * (modality == 'panorama')}"
            f"-seed{int(seed)}-n{int(n_frames)}")
    sensor = {"simulated": True, "seed": int(seed), "route": route, "changes_every_frames": ROUTE_BLOCK_FRAMES}
    if modality == "lidar":
        sensor.update(type="multi-beam lidar", beams=int(lidar_beams), azimuth_steps=int(lidar_azimuth_steps),
                      fov_horizontal_deg=360.0, fov_vertical_deg=list(el_range), max_range_m=80.0,
                      range_noise_m=0.03, dropout=0.05, beam_elevation_error_deg_rms=0.1,
                      beam_range_bias_m_rms=0.02)
    else:
        sensor.update(type="equirectangular panorama", resolution=[int(panorama_height), int(panorama_width)],
                      fov_horizontal_deg=360.0, fov_vertical_deg=180.0, lighting_changes_every_frames=ROUTE_BLOCK_FRAMES)
    (out_dir / "dataset.toml").write_text(_toml({"dataset": {"name": name, "modality": modality}, "sensor": sensor}))
    with open(out_dir / "poses.txt", "w") as fh:
        for P in plan.poses:
            fh.write(" ".join(f"{v:.9e}" for v in P[:3, :].reshape(-1)) + "\n")
    with open(out_dir / "timestamps.txt", "w") as fh:
        fh.writelines(f"{i * FRAME_PERIOD_S:.6f}\n" for i in range(len(plan.poses)))
    frames = range(len(plan.poses))
    if progress is not None:
        frames = progress(frames, total=len(plan.poses), desc=f"simulate {route}")
    world, block, lighting = None, -1, None
    light_rng = np.random.default_rng([int(seed), 0x5A11])
    for i in frames:
        if i // ROUTE_BLOCK_FRAMES != block:
            block = i // ROUTE_BLOCK_FRAMES
            world = town.world(block)
            lighting = random_lighting(light_rng)
        if modality == "lidar":
            pts = render_lidar(world, plan.poses[i], beams=lidar_beams, azimuth_steps=lidar_azimuth_steps,
                               elevation_deg=el_range, range_noise_m=0.03, seed=int(seed) * 1_000_003 + i,
                               beam_elevation_error_deg=el_error, beam_range_bias_m=range_bias)
            pts.astype("<f4").tofile(folder / f"{i:06d}.bin")
        else:
            _write_png(folder / f"{i:06d}.png",
                       render_panorama(world, plan.poses[i], panorama_height, panorama_width, lighting=lighting))
    return out_dir


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise DatasetError("cv2 could not write the image", where=path)
