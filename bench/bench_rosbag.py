"""Reading ROS bags: frames/s on one core and peak RSS against the length of the log.

Writes the six real KITTI scans (124k points, 2 MB each) over and over as sensor_msgs/PointCloud2 at
10 Hz, with nav_msgs/Odometry at 50 Hz beside them, into a ROS 1 bag, a ROS 2 sqlite3 bag and a ROS 2
MCAP bag of each length; then, in a fresh process pinned to one core, opens the log (index the topic,
read the odometry) and decodes every frame in order, as ingest's cursor does. The logs are written by
this script (to --workdir, outside the repository, removed afterwards) and are in the page cache when
read: the figures are decode cost, not disk speed.

    python bench/bench_rosbag.py                      # 200 and 1500 frames (0.4 and 3.0 GB per format)
    python bench/bench_rosbag.py --frames 100 --formats ros1
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import RESULTS, machine  # noqa: E402

KITTI = ROOT.parent / "shared" / "data" / "kitti00_scans"


def write_log(path: Path, kind: str, frames: int) -> Path:
    from tests.bagfiles import BagWriter, kitti_clouds

    clouds = kitti_clouds(KITTI)
    with BagWriter(path, kind) as w:
        for k in range(frames):
            t = 10**18 + k * 100_000_000
            for j in range(5):  # odometry at 50 Hz: 0.8 m per frame, straight ahead
                to = t + j * 20_000_000
                w.write("/odom", "nav_msgs/msg/Odometry", to, w.odometry(0.8 * (k + j / 5), 0.0, 0.0, to))
            w.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", t, w.pointcloud2(clouds[k % 6], t))
    return path


def child(path: Path) -> dict:
    """Open and decode the whole log on one core; print one JSON line."""
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from stages.io import bagstream

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    log = bagstream.open_log(path)
    opened = time.perf_counter()
    points = 0
    for k in range(len(log.log_ns)):
        points += len(bagstream.read_frame(path, log.topic, k, int(log.log_ns[k]), int(log.dup[k])))
    done = time.perf_counter()
    n = len(log.log_ns)
    return {"frames": n, "points_per_frame": round(points / n), "open_s": round(opened - start, 2),
            "read_s": round(done - opened, 2), "frames_per_s": round(n / (done - opened), 1),
            "frames_per_s_with_open": round(n / (done - start), 1),
            "odometry_frames": 0 if log.odometry is None else len(log.odometry),
            "rss_before_mb": round(rss0 / 1024, 1),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="+", default=[200, 1500])
    ap.add_argument("--formats", nargs="+", default=["ros1", "sqlite3", "mcap"])
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/tfvpr-bench-rosbag"))
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child)))
        return
    if not KITTI.is_dir():
        sys.exit(f"{KITTI}: the real KITTI scans are needed")
    info = machine()
    rows = []
    shutil.rmtree(args.workdir, ignore_errors=True)
    args.workdir.mkdir(parents=True)
    try:
        for kind in args.formats:
            for n in args.frames:
                path = args.workdir / (f"{kind}_{n}" + (".bag" if kind == "ros1" else ""))
                t0 = time.perf_counter()
                write_log(path, kind, n)
                size = sum(f.stat().st_size for f in ([path] if path.is_file() else path.iterdir()))
                write_s = time.perf_counter() - t0
                out = subprocess.run([sys.executable, __file__, "--child", str(path)], capture_output=True,
                                     text=True, cwd=ROOT, env=dict(os.environ, OMP_NUM_THREADS="1"))
                if out.returncode:
                    sys.exit(out.stderr)
                row = {"format": kind, "log_gb": round(size / 1e9, 2), "write_s": round(write_s, 1),
                       **json.loads(out.stdout.strip().splitlines()[-1])}
                print(row, flush=True)
                rows.append(row)
                shutil.rmtree(path) if path.is_dir() else path.unlink()
    finally:
        shutil.rmtree(args.workdir, ignore_errors=True)
    RESULTS.mkdir(exist_ok=True)
    result = {"machine": info, "command": "python bench/bench_rosbag.py " + " ".join(sys.argv[1:]), "rows": rows}
    for kind in args.formats:
        mine = sorted((r for r in rows if r["format"] == kind), key=lambda r: r["frames"])
        if len(mine) > 1:
            result.setdefault("rss_growth_mb", {})[kind] = round(mine[-1]["peak_rss_mb"] - mine[0]["peak_rss_mb"], 1)
    (RESULTS / "rosbag.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {RESULTS / 'rosbag.json'}")


if __name__ == "__main__":
    main()
