"""Speed and scale of a full default `tfvpr` run on simulated LiDAR: wall time per stage and in total, peak
RSS, pairs verified per epoch vs N(N-1)/2, the rerun of a finished run as a share of its first run, and the
verify stage through local processes vs a 2-worker dask LocalCluster."""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import RESULTS, ROOT, machine, run_cli, save, stage_seconds, stage_summaries  # noqa: E402


def simulated(n: int, modality: str = "lidar", seed: int = 0) -> Path:
    data = ROOT / "runs" / "bench-data" / f"{modality}-{n}-seed{seed}"
    if not (data / "poses.txt").is_file():
        if data.exists():
            shutil.rmtree(data)
        run_cli("simulate", data, "--modality", modality, "--frames", n, "--seed", seed, "--quiet")
    return data


def verify_local_vs_dask(run_dir: Path) -> dict:
    """The last epoch's candidate pairs, checked again through each executor (same shards)."""
    import pyarrow.parquet as pq

    from pipeline.executors import DaskExecutor, LocalExecutor
    from stages.geometry.paircheck import FrameStore, pairs_array, run_sharded
    from schemas.config import VerifyConfig

    ingest = next(p.parent for p in (run_dir / "cache" / "ingest").glob("*/manifest.json"))
    candidates = sorted((run_dir / "cache" / "expand").glob("*/candidates.parquet"))[0]
    table = pq.read_table(candidates)
    pairs = pairs_array(table.column("src").to_numpy(), table.column("dst").to_numpy())
    store = FrameStore(ingest)
    cfg = VerifyConfig().model_dump()
    out = {"pairs": len(pairs)}
    scratch = run_dir / "bench-verify"
    for name, make in (("local", lambda: LocalExecutor(2)), ("dask", lambda: DaskExecutor("", 2))):
        executor = make()
        if scratch.exists():
            shutil.rmtree(scratch)
        start = time.perf_counter()
        run_sharded(store, pairs, cfg, scratch, executor)
        seconds = time.perf_counter() - start
        executor.close()
        out[name] = {"seconds": round(seconds, 2), "pairs_per_s": round(len(pairs) / seconds, 1)}
    shutil.rmtree(scratch)
    return out


def rerun_only(sizes: list[int]) -> None:
    """Re-time the rerun of each finished scaling run (after a change to what a rerun does); the first-run
    figures stay those of the full sweep, the machine of this measurement is kept beside them."""
    path = RESULTS / "scaling.json"
    data = json.loads(path.read_text())
    for row in data["runs"]:
        if row["frames"] not in sizes:
            continue
        rerun = run_cli("run", simulated(row["frames"]), "--out", ROOT / "runs" / "bench" / f"scaling-{row['frames']}",
                        "--quiet")
        row.update(rerun_seconds=rerun["seconds"], rerun_share=round(rerun["seconds"] / row["seconds"], 4))
        print(row["frames"], rerun["seconds"], row["rerun_share"], flush=True)
    data["rerun_machine"] = machine()
    path.write_text(json.dumps(data, indent=2))
    print(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000, 4000])
    parser.add_argument("--dask-at", type=int, default=2000, help="N at which local vs dask verify is measured")
    parser.add_argument("--rerun-only", action="store_true",
                        help="only time the rerun of the finished runs again and update scaling.json")
    args = parser.parse_args()
    if args.rerun_only:
        return rerun_only(args.sizes)
    rows = []
    for n in args.sizes:
        data = simulated(n)
        run_dir = ROOT / "runs" / "bench" / f"scaling-{n}"
        if run_dir.exists():
            shutil.rmtree(run_dir)
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        first = run_cli("run", data, "--out", run_dir, "--quiet", log=run_dir.with_suffix(".log"))
        rerun = run_cli("run", data, "--out", run_dir, "--quiet")
        verify = stage_summaries(run_dir, "verify")
        calib = stage_summaries(run_dir, "calibrate")
        row = {"frames": n, **first, "stages": stage_seconds(run_dir), "rerun_seconds": rerun["seconds"],
               "rerun_share": round(rerun["seconds"] / first["seconds"], 4),
               "pairs_verified_per_epoch": [v["pairs"] for v in verify],
               "temporal_pairs_calibrated": calib[0]["temporal_pairs"] if calib else 0,
               "brute_force_pairs": n * (n - 1) // 2}
        if n == args.dask_at:
            row["verify_local_vs_dask"] = verify_local_vs_dask(run_dir)
        rows.append(row)
        print(row, flush=True)
    if len(rows) >= 2:
        ns = np.log([r["frames"] for r in rows])
        total = np.polyfit(ns, np.log([r["seconds"] for r in rows]), 1)[0]
        pairs = np.polyfit(ns, np.log([max(1, np.mean(r["pairs_verified_per_epoch"])) for r in rows]), 1)[0]
        exponents = {"total_time": round(float(total), 2), "pairs_verified_per_epoch": round(float(pairs), 2)}
    else:
        exponents = {}
    print(save("scaling", {"runs": rows, "exponents": exponents}))


if __name__ == "__main__":
    main()
