"""How much ground a temporal window covers on real trajectories, with and without ingest.min_spacing
(and ingest.min_turn).

The defaults of the pipeline (temporal.window = 5, the verification thresholds) were set on the
simulator, whose frames are 1.0 m apart (0.8-1.2 m). Real logs are recorded by time: KITTI at 10 Hz
with stops at junctions; the CARMEN logs as their robots sent scans. For each real trajectory in
shared/data and each min_spacing, this prints the frames kept, the share of frames standing still
(< 5 cm from the previous one), and the distance spanned by a window of 5 frames (median, and the share
of windows under 1 m: positives that are the same view at a standstill), and the steps between kept
frames that turn more than 45 degrees (two 180-degree laser scans that far apart share under three
quarters of their view; min_turn keeps the frames of a turn on the spot that min_spacing drops).

    python bench/bench_spacing.py         # writes bench/results/spacing.json
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import RESULTS, machine  # noqa: E402
from stages.io.spacing import thin_indices, turn_degrees, window_spans  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
SPACINGS = (0.0, 0.25, 0.5, 1.0, 2.0)
TURNS = (0.0, 20.0)  # ingest.min_turn, degrees (with min_spacing > 0)
WINDOW = 5
STEEP_TURN_DEG = 45.0


def kitti_positions(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions and orientations of a KITTI pose file (camera frame; distances and turn angles do not
    depend on it), 10 Hz timestamps."""
    vals = np.loadtxt(path).reshape(-1, 3, 4)
    return vals[:, :, 3], np.arange(len(vals)) * 0.1, vals[:, :, :3]


def carmen_positions(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corrected laser positions, timestamps and orientations of a CARMEN log's FLASER lines."""
    from stages.io.carmen import _parse_carmen_log

    scans = _parse_carmen_log(path)  # (points, corrected pose, odometry pose, timestamp) per FLASER line
    poses = np.stack([pose for _, pose, _, _ in scans])
    return poses[:, :3, 3], np.array([stamp for *_, stamp in scans]), poses[:, :3, :3]


def measure(name: str, pos: np.ndarray, ts: np.ndarray, rot: np.ndarray) -> list[dict]:
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    rows = []
    runs = np.zeros(len(pos), dtype=np.int64)
    for s, turn in [(s, t) for s in SPACINGS for t in TURNS if s > 0 or t == 0]:
        keep = thin_indices(runs, ts, pos, s, 0.0, rot, turn)
        p = pos[keep]
        turns = [turn_degrees(a, b) for a, b in zip(rot[keep][:-1], rot[keep][1:])]
        spans = window_spans(p, runs[keep], WINDOW)
        spans = spans[np.isfinite(spans)]
        kept_steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
        rows.append({"trajectory": name, "min_spacing_m": s, "min_turn_deg": turn, "frames": int(len(pos)),
                     "kept": int(len(keep)), "steps_over_45deg": int(np.sum(np.asarray(turns) > STEEP_TURN_DEG)),
                     "standing_share": round(float(np.mean(kept_steps < 0.05)), 3),
                     "median_step_m": round(float(np.median(kept_steps)), 3),
                     "median_window_m": round(float(np.median(spans)), 2),
                     "p90_window_m": round(float(np.percentile(spans, 90)), 2),
                     "windows_under_1m": round(float(np.mean(spans < 1.0)), 3),
                     "raw_median_step_m": round(float(np.median(steps)), 3),
                     "mean_rate_hz": round(float((len(ts) - 1) / (ts[-1] - ts[0])), 2) if ts[-1] > ts[0] else None})
    return rows


def main() -> None:
    rows = []
    for seq in ("00", "05"):
        path = DATA / "kitti_trajectories" / f"{seq}.txt"
        if path.is_file():
            rows += measure(f"kitti{seq}", *kitti_positions(path))
    for log in sorted((DATA / "carmen").glob("*.log.gz")):
        rows += measure(log.name.split("-")[0], *carmen_positions(log))
    if not rows:
        sys.exit(f"{DATA}: no trajectories found")
    for r in rows:
        print({k: v for k, v in r.items() if k not in ("raw_median_step_m",)})
    RESULTS.mkdir(exist_ok=True)
    out = {"machine": machine(), "command": "python bench/bench_spacing.py", "window": WINDOW,
           "simulator_spacing_m": "1.0 (0.8-1.2)", "rows": rows}
    (RESULTS / "spacing.json").write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
