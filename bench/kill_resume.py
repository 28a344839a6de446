"""Kill anywhere, resume exactly: SIGKILL a real `pipeline.cli run` at seeded moments inside every stage,
resume it each time, and check the final exports are byte-identical to an uninterrupted run's.

    python bench/kill_resume.py                      # 120 simulated frames, >= 24 kills
    python bench/kill_resume.py --kills 40 --frames 200 --workdir /tmp/kr

Kill moments come from the stage timings of a first, uninterrupted (reference) run: every planned node
(ingest, temporal, calibrate, train@1, ...) gets at least one kill, the rest go to the stages that take
longest; a kill aimed at node X waits until this attempt logs the node before X (so X has just started),
then sleeps a seeded fraction of X's reference duration. Where the kill really landed is read back from
the attempt's log: the first planned node it did not finish. The whole process group is killed (the CLI
and its worker processes), as a crash or `kill -9` of the job would. After the kills of a round the run
is resumed to completion and its exports compared with the reference; a run that finishes before its
planned kill, or a kill that overshot past the next kill's target, ends the round and the remaining kills
go to a fresh run directory (so every kill is aimed at a node that has not run yet).

Writes bench/results/kill_resume.json. Also used, with a few kills, by tests/test_reliability.py.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
# Small settings: every stage runs, verify works in many small shards so kills land between shards too.
FAST_ARGS = ["--epochs", "2", "--set", "ingest.lidar_points=256", "--set", "train.queries_per_batch=8",
             "--set", "verify.shard_pairs=16"]
STALE_LOCK = "taking over a stale lock"
POLL_S = 0.005


def cli_command(dataset: Path, run_dir: Path, args: list[str]) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", "run", str(dataset), "--out", str(run_dir), *args]


def start_run(dataset: Path, run_dir: Path, args: list[str], log_path: Path) -> subprocess.Popen:
    """The CLI in its own session (so its whole process group can be signalled), stderr into log_path.
    Not --quiet: the per-node 'reused' / 'ran in' lines are how the harness follows progress."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with open(log_path, "wb") as err:
        return subprocess.Popen(cli_command(dataset, run_dir, args), cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                stderr=err, start_new_session=True)


def finished_nodes(log_text: str) -> list[str]:
    """Node ids this attempt reused or ran, in order."""
    out = []
    for line in log_text.splitlines():
        parts = line.split()
        if len(parts) >= 2 and (parts[1] == "reused" or " ran in " in line):
            out.append(parts[0])
    return out


def _started(log_text: str, previous: str | None) -> bool:
    """Has the node after `previous` started? (None: the first node, right after the dataset line.)"""
    if previous is None:
        return any(line.startswith("dataset ") for line in log_text.splitlines())
    return previous in finished_nodes(log_text)


def _read(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except FileNotFoundError:
        return ""


def reference_run(dataset: Path, run_dir: Path, args: list[str], timeout: float = 1800) -> dict:
    """An uninterrupted run: node order and per-node seconds (from the entry manifests)."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    log_path = run_dir.parent / f"{run_dir.name}.stderr"
    started = time.perf_counter()
    proc = start_run(dataset, run_dir, args, log_path)
    rc = proc.wait(timeout)
    wall = time.perf_counter() - started
    text = _read(log_path)
    if rc != 0:
        raise RuntimeError(f"reference run failed (rc {rc}):\n{text[-3000:]}")
    seconds = {}
    for manifest in (run_dir / "cache").glob("*/*/manifest.json"):
        info = json.loads(manifest.read_text())
        seconds[info["node"]] = float(info["seconds"])
    order = finished_nodes(text)
    return {"order": order, "seconds": {n: seconds.get(n, 0.0) for n in order}, "wall_s": round(wall, 2)}


@dataclass
class Kill:
    target: str  # the node the kill was aimed at
    fraction: float  # of the target's reference duration, after the target started
    outcome: str = ""  # killed | finished (the run completed before the kill) | failed
    landed: str = ""  # the node running when the kill arrived (first planned node not finished)
    delay_s: float = 0.0
    attempt_s: float = 0.0
    took_over_stale_lock: bool = False  # this attempt found the lock of the previous kill and took it over
    shards_kept: int = 0  # verify / calibrate shards left in a resumable .partial by this kill
    round: int = 0


def plan_kills(order: list[str], seconds: dict[str, float], count: int, seed: int,
               targets: list[str] | None = None) -> list[Kill]:
    """Seeded kill plan: each node (or each of `targets`) once, the rest weighted by reference duration;
    sorted in run order so one run directory can take them one after another."""
    rng = np.random.default_rng(seed)
    nodes = list(targets) if targets else list(order)
    chosen = list(nodes[:count]) if count < len(nodes) else list(nodes)
    if count > len(chosen):
        weights = np.array([max(seconds.get(n, 0.0), 0.05) for n in nodes])
        extra = rng.choice(len(nodes), size=count - len(chosen), p=weights / weights.sum())
        chosen += [nodes[i] for i in extra]
    kills = [Kill(target=n, fraction=float(rng.uniform(0.0, 1.0))) for n in chosen]
    return sorted(kills, key=lambda k: (order.index(k.target), k.fraction))


def complete_nodes(run_dir: Path) -> set[str]:
    """Node ids with a complete cache entry (manifest written) in this run directory."""
    nodes = set()
    for manifest in (run_dir / "cache").glob("*/*/manifest.json"):
        if not manifest.parent.name.endswith(".partial"):
            nodes.add(json.loads(manifest.read_text())["node"])
    return nodes


def _shards_in_partials(run_dir: Path) -> int:
    return sum(1 for _ in (run_dir / "cache").glob("*/*.partial/shards/shard_*.parquet"))


def kill_once(dataset: Path, run_dir: Path, args: list[str], order: list[str], seconds: dict[str, float],
              kill: Kill, log_path: Path, timeout: float) -> None:
    """One attempt: start (resume) the run, SIGKILL its process group inside kill.target."""
    index = order.index(kill.target)
    previous = order[index - 1] if index else None
    kill.delay_s = round(kill.fraction * seconds.get(kill.target, 0.0), 4)
    started = time.perf_counter()
    proc = start_run(dataset, run_dir, args, log_path)
    try:
        while not _started(_read(log_path), previous):
            if proc.poll() is not None:
                break
            if time.perf_counter() - started > timeout:
                raise TimeoutError(f"{kill.target} did not start within {timeout} s")
            time.sleep(POLL_S)
        if proc.poll() is None:
            time.sleep(kill.delay_s)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            kill.outcome = "killed"
        else:
            kill.outcome = "finished" if proc.returncode == 0 else "failed"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    kill.attempt_s = round(time.perf_counter() - started, 2)
    text = _read(log_path)
    done = set(finished_nodes(text))
    kill.landed = next((n for n in order if n not in done), "exit")
    if not any(line.startswith("dataset ") for line in text.splitlines()):
        kill.landed = "startup"
    kill.took_over_stale_lock = STALE_LOCK in text
    kill.shards_kept = _shards_in_partials(run_dir)
    if kill.outcome == "failed":
        raise RuntimeError(f"attempt aimed at {kill.target} failed (rc {proc.returncode}):\n{text[-3000:]}")


def resume_to_end(dataset: Path, run_dir: Path, args: list[str], log_path: Path, timeout: float) -> str:
    proc = start_run(dataset, run_dir, args, log_path)
    try:
        rc = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise
    text = _read(log_path)
    if rc != 0:
        raise RuntimeError(f"resume failed (rc {rc}):\n{text[-3000:]}")
    return text


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def same_value(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b))
    return a == b


def compare_runs(reference: Path, other: Path) -> list[str]:
    """Differences between two runs' results (empty = identical): edges.parquet column by column,
    descriptors.npy exactly, and every file of export/ and model/ (and report/metrics.json) byte for byte."""
    import pyarrow.parquet as pq

    problems = []
    ref_edges, new_edges = reference / "export" / "edges.parquet", other / "export" / "edges.parquet"
    if not new_edges.is_file():
        return [f"{new_edges} missing"]
    a, b = pq.read_table(ref_edges), pq.read_table(new_edges)
    if not a.schema.equals(b.schema, check_metadata=True):
        problems.append("edges.parquet: schema or metadata differ")
    if a.num_rows != b.num_rows:
        problems.append(f"edges.parquet: {a.num_rows} vs {b.num_rows} rows")
    else:
        for name in a.column_names:
            x, y = a.column(name).to_pylist(), b.column(name).to_pylist()
            bad = [i for i, (p, q) in enumerate(zip(x, y)) if not same_value(p, q)]
            if bad:
                problems.append(f"edges.parquet column {name}: {len(bad)} rows differ (first: row {bad[0]})")
    da, db = np.load(reference / "export" / "descriptors.npy"), np.load(other / "export" / "descriptors.npy")
    if da.dtype != db.dtype or da.shape != db.shape or not np.array_equal(da, db):
        problems.append("descriptors.npy differs")
    for folder in ("export", "model"):
        ref_files = {p.relative_to(reference): p for p in (reference / folder).rglob("*")
                     if p.is_file() and p.name != ".entry"}
        new_files = {p.relative_to(other): p for p in (other / folder).rglob("*")
                     if p.is_file() and p.name != ".entry"}
        if set(ref_files) != set(new_files):
            problems.append(f"{folder}/: file lists differ ({sorted(map(str, set(ref_files) ^ set(new_files)))})")
        for rel in sorted(set(ref_files) & set(new_files)):
            if _sha256(ref_files[rel]) != _sha256(new_files[rel]):
                problems.append(f"{rel}: bytes differ")
    metrics, other_metrics = reference / "report" / "metrics.json", other / "report" / "metrics.json"
    if metrics.is_file() and not other_metrics.is_file():
        problems.append(f"{other_metrics} missing")
    elif metrics.is_file() and metrics.read_bytes() != other_metrics.read_bytes():
        problems.append("report/metrics.json differs")
    return problems


@dataclass
class Campaign:
    kills: list[Kill] = field(default_factory=list)
    rounds: list[dict] = field(default_factory=list)  # per run directory: kills, differences
    seconds: float = 0.0

    @property
    def killed(self) -> list[Kill]:
        return [k for k in self.kills if k.outcome == "killed"]

    @property
    def survived(self) -> int:
        """Kills whose run, resumed to the end, gave results identical to the reference."""
        clean = {r["round"] for r in self.rounds if not r["differences"]}
        return sum(1 for k in self.killed if k.round in clean)

    def spread(self) -> dict[str, int]:
        """Kills by the stage they landed in (train@1 and train@2 both count as train)."""
        return dict(Counter(k.landed.split("@")[0] for k in self.killed))


def run_campaign(dataset: Path, workdir: Path, args: list[str], reference_dir: Path, order: list[str],
                 seconds: dict[str, float], kills: list[Kill], timeout: float = 1800,
                 say=lambda text: None) -> Campaign:
    campaign = Campaign(kills=kills)
    started = time.perf_counter()
    pending = list(kills)
    round_no = 0
    while pending:
        round_no += 1
        run_dir = workdir / f"round{round_no}"
        if run_dir.exists():
            shutil.rmtree(run_dir)
        in_round: list[Kill] = []
        completed = False
        while pending and not completed:
            if in_round and pending[0].target in complete_nodes(run_dir):
                break  # an earlier kill overshot past this target: aim at it in a fresh run directory
            kill = pending.pop(0)
            kill.round = round_no
            kill_once(dataset, run_dir, args, order, seconds, kill,
                      workdir / f"round{round_no}.attempt{len(in_round) + 1}.stderr", timeout)
            in_round.append(kill)
            completed = kill.outcome == "finished"
            say(f"  round {round_no} kill {len(in_round):>2}: aimed at {kill.target:<10} +{kill.delay_s:6.2f} s "
                f"-> {kill.outcome:<8} in {kill.landed:<10} (attempt {kill.attempt_s:5.1f} s"
                f"{', took over stale lock' if kill.took_over_stale_lock else ''}"
                f"{f', {kill.shards_kept} shards kept' if kill.shards_kept else ''})")
        if not completed:
            resume_to_end(dataset, run_dir, args, workdir / f"round{round_no}.final.stderr", timeout)
        differences = compare_runs(reference_dir, run_dir)
        campaign.rounds.append({"round": round_no, "kills": len(in_round),
                                "killed": sum(k.outcome == "killed" for k in in_round),
                                "differences": differences})
        say(f"  round {round_no}: {'identical to the reference' if not differences else differences}")
    campaign.seconds = round(time.perf_counter() - started, 1)
    return campaign


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=120, help="simulated LiDAR frames")
    parser.add_argument("--dataset", type=Path, default=None, help="use this dataset instead of simulating")
    parser.add_argument("--kills", type=int, default=24, help="SIGKILLs in total (>= 20 for the full check)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill plan")
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/tfvpr-kill-resume"))
    parser.add_argument("--timeout", type=float, default=1800, help="seconds per attempt")
    parser.add_argument("--out", type=Path, default=RESULTS / "kill_resume.json")
    parser.add_argument("extra", nargs="*", help="more CLI arguments after --, e.g. -- --set run.workers=1")
    opts = parser.parse_args()

    sys.path.insert(0, str(ROOT))
    workdir = opts.workdir
    workdir.mkdir(parents=True, exist_ok=True)
    dataset = opts.dataset
    if dataset is None:
        from stages.sim.dataset import simulate_dataset

        dataset = workdir / f"sim-lidar-{opts.frames}"
        if not (dataset / "poses.txt").is_file():
            if dataset.exists():
                shutil.rmtree(dataset)
            simulate_dataset(dataset, "lidar", opts.frames, seed=3)
    args = FAST_ARGS + list(opts.extra)
    print(f"reference run on {dataset} ({' '.join(args)}) ...", flush=True)
    ref = reference_run(dataset, workdir / "reference", args, opts.timeout)
    print("  " + ", ".join(f"{n} {s:.1f}s" for n, s in ref["seconds"].items()) + f"; wall {ref['wall_s']} s")
    kills = plan_kills(ref["order"], ref["seconds"], opts.kills, opts.seed)
    campaign = run_campaign(dataset, workdir, args, workdir / "reference", ref["order"], ref["seconds"], kills,
                            opts.timeout, say=lambda text: print(text, flush=True))
    identical = all(not r["differences"] for r in campaign.rounds)
    survived = campaign.survived
    print(f"kills survived: {survived} / {len(campaign.killed)} "
          f"({len(campaign.kills) - len(campaign.killed)} planned kills came after the run had finished)")
    print("per-stage spread: " + ", ".join(f"{k} {v}" for k, v in sorted(campaign.spread().items())))
    print(f"stale locks taken over: {sum(k.took_over_stale_lock for k in campaign.kills)}; "
          f"results identical to the uninterrupted run: {identical}")
    load = os.getloadavg()
    result = {
        "dataset": str(dataset), "frames": opts.frames if opts.dataset is None else None, "args": args,
        "seed": opts.seed, "reference": ref, "kills_planned": len(campaign.kills), "kills": len(campaign.killed),
        "kills_survived": survived, "identical": identical, "per_stage": campaign.spread(),
        "per_node": dict(Counter(k.landed for k in campaign.killed)),
        "stale_locks_taken_over": sum(k.took_over_stale_lock for k in campaign.kills),
        "rounds": campaign.rounds, "attempts": [asdict(k) for k in campaign.kills],
        "seconds": campaign.seconds, "cpus": os.cpu_count(), "loadavg_at_end": [round(x, 2) for x in load],
        "note": "timings taken on a shared machine; see loadavg",
    }
    opts.out.parent.mkdir(parents=True, exist_ok=True)
    opts.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {opts.out}")
    if not identical:
        sys.exit(1)


if __name__ == "__main__":
    main()
