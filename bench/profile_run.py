"""Where the time of a full default `tfvpr` run goes: the run in-process under cProfile, per-stage wall
seconds and the top functions by cumulative and by self time, plus a fingerprint of its results.

Ingest and verify work normally runs in joblib loky worker processes (pipeline/executors.py), which a
profiler of the main process cannot see. LocalExecutor runs the items in the calling process when
run.workers = 1 (same single-threaded numerics as a worker: results match bit for bit), so by default the
run is profiled with --workers 1 and every prepare_chunk / check_shard call is in the profile. Stage seconds
are then the serial cost of each stage (about twice the wall time of the default 2-worker run for ingest,
calibrate and verify). --no-profile times the run without the profiler's overhead."""
from __future__ import annotations

import argparse
import cProfile
import hashlib
import io
import json
import pstats
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.bench_scaling import simulated  # noqa: E402
from bench.common import ROOT, save, stage_seconds  # noqa: E402


DRIVERS = ("bench/", "pipeline/job.py", "pipeline/runner.py", "pipeline/executors.py", "pipeline/progress.py")


def _where(func: tuple) -> str:
    filename, line, _ = func
    if filename == "~":
        return "<built-in>"
    path = Path(filename)
    try:
        return f"{path.resolve().relative_to(ROOT)}:{line}"
    except ValueError:
        parts = path.parts
        tail = parts[parts.index("site-packages") + 1:] if "site-packages" in parts else parts[-2:]
        return f"{'/'.join(tail)}:{line}"


def top_functions(stats: pstats.Stats, key: str, count: int, total: float) -> list[dict]:
    """The `count` functions with the most cumulative ("cum") or self ("self") seconds."""
    rows = []
    for func, (_, ncalls, tottime, cumtime, _) in stats.stats.items():  # type: ignore[attr-defined]
        rows.append({"function": func[2], "where": _where(func), "calls": ncalls,
                     "self_s": round(tottime, 3), "cumulative_s": round(cumtime, 3)})
    field = "cumulative_s" if key == "cum" else "self_s"
    rows.sort(key=lambda r: r[field], reverse=True)
    if key == "cum":  # the driver frames above the stages (run_job, Runner, executor, progress) say nothing
        rows = [r for r in rows if not r["where"].startswith(DRIVERS)]
    out = rows[:count]
    for r in out:
        r["seconds"] = r[field]
        r["share"] = round(r[field] / total, 4) if total else 0.0
    return out


def fingerprint(run_dir: Path) -> dict[str, str]:
    """sha256 of what the run decided: checked pairs (calibrate, verify per epoch), descriptors, metrics."""
    import numpy as np
    import pyarrow.parquet as pq

    out: dict[str, str] = {}
    for manifest in sorted(run_dir.glob("cache/*/*/manifest.json")):
        info = json.loads(manifest.read_text())
        node, entry = info["node"], manifest.parent
        for name in ("temporal_checks.parquet", "verified.parquet"):
            if (entry / name).is_file():
                table = pq.read_table(entry / name)
                text = json.dumps(table.to_pydict(), sort_keys=True, default=str)
                out[f"{node}/{name}"] = hashlib.sha256(text.encode()).hexdigest()[:16]
        if (entry / "descriptors.npy").is_file():
            out[f"{node}/descriptors.npy"] = hashlib.sha256(np.load(entry / "descriptors.npy").tobytes()).hexdigest()[:16]
    metrics = run_dir / "report" / "metrics.json"
    if metrics.is_file():
        out["report/metrics.json"] = hashlib.sha256(metrics.read_bytes()).hexdigest()[:16]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1000, help="simulated LiDAR frames")
    parser.add_argument("--seed", type=int, default=0, help="simulation and run seed")
    parser.add_argument("--workers", type=int, default=1,
                        help="run.workers; 1 = ingest / verify work in this process, visible to the profiler")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="extra section.key=value")
    parser.add_argument("--top", type=int, default=15, help="functions listed per ranking")
    parser.add_argument("--no-profile", action="store_true", help="time the run without cProfile")
    parser.add_argument("--name", default="profile", help="bench/results/NAME.json")
    args = parser.parse_args()

    from pipeline.cli import _setup_logging
    from pipeline.config import resolve_config
    from pipeline.job import run_job

    data = simulated(args.frames, seed=args.seed)
    run_dir = ROOT / "runs" / "bench" / f"profile-{args.frames}"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    _setup_logging(quiet=True)
    conf = resolve_config(overrides=[f"run.workers={args.workers}", *args.overrides], seed=args.seed)

    profiler = None if args.no_profile else cProfile.Profile()
    start = time.perf_counter()
    error = None
    if profiler is not None:
        profiler.enable()
    try:
        run_job(data, run_dir, conf, set(), quiet=True, argv=sys.argv)
    except Exception as exc:  # keep the profile of the stages that ran
        error = f"{type(exc).__name__}: {exc}"
    finally:
        if profiler is not None:
            profiler.disable()
    seconds = time.perf_counter() - start

    result = {"frames": args.frames, "seed": args.seed, "workers": args.workers, "overrides": args.overrides,
              "profiled": profiler is not None, "seconds": round(seconds, 2), "stages": stage_seconds(run_dir),
              "fingerprint": fingerprint(run_dir)}
    if error:
        result["error"] = error
    if profiler is not None:
        stats = pstats.Stats(profiler, stream=io.StringIO())
        total = stats.total_tt  # type: ignore[attr-defined]
        result["profiled_seconds"] = round(total, 2)
        result["top_cumulative"] = top_functions(stats, "cum", args.top, total)
        result["top_self"] = top_functions(stats, "self", args.top, total)
        stats.dump_stats(str(run_dir / "profile.pstats"))
    print(json.dumps({k: result[k] for k in ("seconds", "stages")}), flush=True)
    for key in ("top_cumulative", "top_self"):
        for r in result.get(key, []):
            print(f"{key:<15} {r['seconds']:8.2f} s {r['share']:6.1%}  {r['function']}  {r['where']}")
    print(save(args.name, result))
    if error:
        sys.exit(f"the run failed: {error}")


if __name__ == "__main__":
    main()
