"""`make bench`: every benchmark in one go (about an hour on 2 cores), then bench/results/tables.md."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent
STEPS = [
    ["bench_train.py"],
    ["bench_icp.py"],
    ["bench_ransac.py"],
    ["bench_expand.py"],
    ["bench_scaling.py"],
    ["bench_quality.py"],
    ["bench_lidar_checks.py", "runs/bench/quality-lidar-300-tfvpr"],  # offline on the run bench_quality made
    ["bench_rosbag.py"],
    ["bench_spacing.py"],
]


def main() -> None:
    for step in STEPS:
        print(f"== {' '.join(step)}", flush=True)
        subprocess.run([sys.executable, str(BENCH / step[0]), *step[1:]], check=True, cwd=BENCH.parent)
    subprocess.run([sys.executable, str(BENCH / "tables.py")], check=True, cwd=BENCH.parent)


if __name__ == "__main__":
    main()
