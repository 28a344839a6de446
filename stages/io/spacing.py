"""Thin a time-ordered frame sequence by distance travelled, turn and time, before anything else reads it.

Real logs are recorded at 10-20 Hz and stop at junctions and doors: without thinning, a temporal window
of n frames spans n frames of standing still. A frame is kept when it is at least `min_interval` seconds
from the last kept frame of its run and either at least `min_spacing` metres from it or turned by at least
`min_turn` degrees from it (by odometry); the first frame of each run is always kept. The turn is the
motion filter of laser SLAM systems (Cartographer's max_angle_radians, gmapping's angularUpdate): a robot
that turns on the spot moves too little to keep a frame, and two 180-degree scans 150 degrees apart share
too little to register. A criterion whose data the dataset lacks (no odometry, no timestamps) does not
apply.
"""
from __future__ import annotations

import numpy as np


def turn_degrees(rotation_a: np.ndarray, rotation_b: np.ndarray) -> float:
    """Angle (degrees) of the rotation between two 3x3 orientations."""
    cos = (np.trace(rotation_a.T @ rotation_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def thin_indices(runs: np.ndarray, timestamps: np.ndarray | None, positions: np.ndarray | None,
                 min_spacing: float, min_interval: float, rotations: np.ndarray | None = None,
                 min_turn: float = 0.0) -> np.ndarray:
    """Indices (int64, increasing) of the frames to keep. `positions` (N, 3) odometry positions,
    `rotations` (N, 3, 3) odometry orientations, `timestamps` (N,) seconds; any may be None."""
    runs = np.asarray(runs)
    n = len(runs)
    use_space = min_spacing > 0 and positions is not None
    use_time = min_interval > 0 and timestamps is not None
    use_turn = use_space and min_turn > 0 and rotations is not None  # the turn only adds frames thinning drops
    if not (use_space or use_time) or n == 0:
        return np.arange(n, dtype=np.int64)
    pos = np.asarray(positions, dtype=np.float64) if use_space else None
    rot = np.asarray(rotations, dtype=np.float64) if use_turn else None
    ts = np.asarray(timestamps, dtype=np.float64) if use_time else None
    keep = [0]
    last = 0
    spacing2 = float(min_spacing) ** 2
    for i in range(1, n):
        if runs[i] != runs[last]:
            keep.append(i)
            last = i
            continue
        if use_time and ts[i] - ts[last] < min_interval:
            continue
        if use_space:
            d = pos[i] - pos[last]
            if float(d @ d) < spacing2 and not (use_turn and turn_degrees(rot[last], rot[i]) >= min_turn):
                continue
        keep.append(i)
        last = i
    return np.asarray(keep, dtype=np.int64)


def window_spans(positions: np.ndarray, runs: np.ndarray, window: int) -> np.ndarray:
    """Metres between frame i and frame i + window of the same run (NaN where there is none): how much
    ground a temporal window covers. Used to measure the spacing defaults."""
    pos = np.asarray(positions, dtype=np.float64)
    runs = np.asarray(runs)
    out = np.full(len(pos), np.nan)
    if len(pos) > window:
        same = runs[window:] == runs[:-window]
        d = np.linalg.norm(pos[window:] - pos[:-window], axis=1)
        out[:-window] = np.where(same, d, np.nan)
    return out


def thin_dataset(spec, min_spacing: float, min_interval: float, min_turn: float = 0.0):
    """(spec of the kept frames, frames dropped): `thin_indices` on a DatasetSpec by its odometry (never
    its ground-truth poses) and timestamps; the same spec when nothing is dropped."""
    import dataclasses

    odometry = getattr(spec, "odometry", None)
    runs = np.asarray([rec.run for rec in spec.frames])
    keep = thin_indices(runs, spec.timestamps, None if odometry is None else odometry[:, :3, 3],
                        min_spacing, min_interval, None if odometry is None else odometry[:, :3, :3], min_turn)
    if len(keep) == len(spec.frames):
        return spec, 0

    def pick(values):
        return None if values is None else values[keep]

    thinned = dataclasses.replace(
        spec, frames=[spec.frames[i] for i in keep], poses=pick(spec.poses), timestamps=pick(spec.timestamps),
        odometry=pick(odometry),
        inline_points=None if spec.inline_points is None else [spec.inline_points[i] for i in keep])
    return thinned, len(spec.frames) - len(keep)
