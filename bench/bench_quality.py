"""Quality ablation: sptm, sptm+a, sptm+f, tfvpr, supervised and the modality's training-free baseline
(scancontext for LiDAR and 2D laser, vlad for panoramas) on simulated LiDAR (opposite-direction revisits),
simulated panoramas and the real CARMEN log (2D laser, real revisits; skipped when ../shared/data is absent).

Drives that look like real ones (`kitti00:N`, `kitti05:N`: simulated LiDAR along the real KITTI odometry
trajectories resampled to N frames; `reverse:N`: out and back on the other lane, every revisit in the opposite
direction), with parked cars, pedestrians, bins and a few poles changing between visits, range noise and a
little beam miscalibration (stages/sim/street.py, track.py). Deterministic from the seed (0)."""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.bench_scaling import simulated  # noqa: E402
from bench.common import RESULTS, ROOT, run_cli, save  # noqa: E402

VARIANTS = ("sptm", "sptm+a", "sptm+f", "tfvpr", "supervised", "baseline")
BASELINES = {"lidar": "scancontext", "carmen": "scancontext", "panorama": "vlad", "kitti00": "scancontext",
             "kitti05": "scancontext", "reverse": "scancontext",
             "panorama-reverse": "vlad", "panorama-kitti00": "vlad"}  # "baseline" per dataset
KITTI = ROOT.parent / "shared" / "data" / "kitti_trajectories"
# beside the defaults (polar backbone, candidates from the learned and the training-free space): the
# PointNetVLAD backbone with learned candidates only (the pipeline before issue 13), the polar backbone with
# learned candidates only, and on the short LiDAR sequence longer training and PointNetVLAD's yaw-invariant
# pooling (net.yaw_orbit = 4); (variant, label, extra CLI arguments)
POINTNET = ["--set", "net.backbone=pointnetvlad"]
LEARNED_ONLY = ["--set", 'expand.sources=["learned"]']
ROUTE_EXTRA = [("tfvpr", "pointnetvlad, learned candidates only", POINTNET + LEARNED_ONLY),
               ("sptm", "pointnetvlad", POINTNET),
               ("tfvpr", "learned candidates only", LEARNED_ONLY)]
EXTRA = {"lidar": [("sptm", "10 epochs", ["--epochs", "10"]), ("tfvpr", "10 epochs", ["--epochs", "10"]),
                   ("sptm", "pointnetvlad yaw_orbit 4", POINTNET + ["--set", "net.yaw_orbit=4"]),
                   ("tfvpr", "pointnetvlad yaw_orbit 4", POINTNET + ["--set", "net.yaw_orbit=4"]), *ROUTE_EXTRA],
         "kitti00": ROUTE_EXTRA, "kitti05": ROUTE_EXTRA, "reverse": ROUTE_EXTRA}
CARMEN = ROOT.parent / "shared" / "data" / "carmen" / "fhw-corrected.log.gz"


def dataset(spec: str) -> Path | None:
    kind, _, size = spec.partition(":")
    if kind == "carmen":
        if not CARMEN.is_file():
            return None
        folder = ROOT / "runs" / "bench-data" / "carmen-fhw"
        folder.mkdir(parents=True, exist_ok=True)
        link = folder / CARMEN.name
        if not link.exists():
            link.symlink_to(CARMEN)  # read in place, never copied
        return folder
    if kind in ("kitti00", "kitti05", "reverse", "panorama-reverse", "panorama-kitti00"):
        return route_drive(kind, int(size))
    return simulated(int(size), kind)


def route_drive(kind: str, n: int, seed: int = 0) -> Path | None:
    """A simulated drive along a real KITTI trajectory, or the out-and-back reverse case (written once);
    "panorama-" cases are the same drives seen by a panorama camera, the light changing between visits."""
    from stages.sim.dataset import simulate_route_dataset

    data = ROOT / "runs" / "bench-data" / f"{kind}-{n}-seed{seed}"
    if (data / "done").is_file():
        return data
    modality, route = ("panorama", kind[9:]) if kind.startswith("panorama-") else ("lidar", kind)
    trajectory = KITTI / f"{route[5:]}.txt" if route.startswith("kitti") else None
    if trajectory is not None and not trajectory.is_file():
        return None
    if data.exists():
        shutil.rmtree(data)
    simulate_route_dataset(data, "kitti" if trajectory else "reverse", n, seed, trajectory=trajectory,
                           modality=modality)
    (data / "done").write_text("")
    return data


def resolve(variant: str, spec: str) -> str:
    return BASELINES[spec.partition(":")[0]] if variant == "baseline" else variant


def row(run_dir: Path, variant: str, timing: dict) -> dict:
    m = json.loads((run_dir / "report" / "metrics.json").read_text())
    f = m["final"]
    return {"variant": variant, "recall@1": f["recall@1"], "recall@5": f["recall@5"], "recall@10": f["recall@10"],
            "hd_mean": f["hd_mean"], "hd_mean_diverse_gt": f["hd_mean_diverse_gt"],
            "verified_precision": m["edges"]["verified"]["precision"], "verified_edges": m["edges"]["verified"]["n_edges"],
            "revisit_coverage": m["revisit_coverage"]["verified"]["share"], "seconds": timing["seconds"],
            "machine": timing["machine"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--datasets", nargs="+", default=["lidar:300", "panorama:100", "carmen"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    parser.add_argument("--epochs", type=int, default=None, help="default: the pipeline default")
    parser.add_argument("--extra", nargs="*", default=None, help="labels of the extra rows to run (default: all)")
    args = parser.parse_args()
    previous = RESULTS / "quality.json"
    for spec in args.datasets:
        data = dataset(spec)
        if data is None:
            print(f"skipping {spec}: data not present")
            continue
        rows = []
        kind = spec.partition(":")[0]
        epochs = ["--epochs", args.epochs] if args.epochs else []
        runs = [(resolve(v, spec), resolve(v, spec), epochs) for v in args.variants]
        runs += [(v, f"{v} ({what})", extra) for v, what, extra in EXTRA.get(kind, [])
                 if v in args.variants and not args.epochs and (args.extra is None or what in args.extra)]
        order = [resolve(v, spec) for v in VARIANTS] + [f"{v} ({what})" for v, what, _ in EXTRA.get(kind, [])]
        for variant, name, extra in runs:
            slug = name.replace(" (", "-").replace(")", "").replace(", ", "-").replace(" ", "-")
            run_dir = ROOT / "runs" / "bench" / f"quality-{spec.replace(':', '-')}-{slug}"
            if run_dir.exists():
                shutil.rmtree(run_dir)
            run_dir.parent.mkdir(parents=True, exist_ok=True)
            timing = run_cli("run", data, "--out", run_dir, "--variant", variant, "--quiet", *extra,
                             log=run_dir.with_suffix(".log"))
            rows.append(row(run_dir, name, timing))
            print(spec, rows[-1], flush=True)
            # after each run, read anew (another sweep may have written since) and keep the other rows: a
            # cut-short sweep keeps what it measured
            tables = json.loads(previous.read_text())["tables"] if previous.is_file() else {}
            done = {r["variant"]: r for r in tables.get(spec, [])}
            done[name] = rows[-1]
            # rows labelled by hand (earlier code, other settings) stay after the sweep's own
            tables[spec] = [done[v] for v in order if v in done] + [r for v, r in done.items() if v not in order]
            save("quality", {"tables": tables})
    print(RESULTS / "quality.json")


if __name__ == "__main__":
    main()
