"""Render bench/results/*.json as the Markdown tables the README shows (bench/results/tables.md)."""
from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def load(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)


def table(headers: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def machine_line(data: dict) -> str:
    m = data.get("machine", {})
    if not m:
        return "_machine not recorded by this run (same `make bench` run as the tables around it)_"
    cores = m.get("cores", m.get("cpus"))
    load = m.get("load_avg_1min", m.get("load_average_1min"))
    return f"_{cores} cores, {m.get('cpu', 'cpu n/a')}, {m.get('date', 'date n/a')}, load {load} at start_"


def run_on(result: dict) -> str:
    """Where and under what load one result row was measured (rows of older runs did not record it)."""
    m = result.get("machine")
    if not m:
        return "not recorded"
    at = f" at the {m['load_at']}" if m.get("load_at") else ""
    return f"{m.get('cores', m.get('cpus'))} cores, {m.get('date')}, load {m.get('load_avg_1min')}{at}"


def main() -> None:
    parts = []
    if (q := load("quality")):
        for spec, rows in q["tables"].items():
            parts.append(f"### Quality: {spec}\n" + "_each row: the machine's date and load when that run started_"
                         + "\n\n" + table(
                ["variant", "R@1", "R@5", "R@10", "HD", "HD (diverse GT)", "verified precision", "verified edges",
                 "revisit coverage", "seconds", "run on"],
                [[r["variant"], r["recall@1"], r["recall@5"], r["recall@10"], r["hd_mean"], r["hd_mean_diverse_gt"],
                  r["verified_precision"], r["verified_edges"], r["revisit_coverage"], r["seconds"], run_on(r)]
                 for r in rows]))
    if (lat := load("lateral")):
        names = [k for k in lat["rows"][0] if k != "offset_m"]
        parts.append(f"### Lateral-offset sensitivity, opposite heading ({lat['references']} places of the reverse "
                     f"route, `python bench/bench_lateral.py`)\n" + machine_line(lat) + "\n\n"
                     + table(["offset m", *names], [[r["offset_m"], *[r[k] for k in names]] for r in lat["rows"]]))
    if (s := load("scaling")):
        parts.append("### Speed and scale (simulated LiDAR, default tfvpr)\n" + machine_line(s) + "\n\n" + table(
            ["N", "total s", "peak RSS MB", "ingest", "calibrate", "train", "expand", "verify", "export",
             "evaluate", "pairs verified / epoch", "N(N-1)/2", "rerun share"],
            [[r["frames"], r["seconds"], r["peak_rss_mb"], *[r["stages"].get(k) for k in
              ("ingest", "calibrate", "train", "expand", "verify", "export", "evaluate")],
              "/".join(map(str, r["pairs_verified_per_epoch"])), r["brute_force_pairs"], r["rerun_share"]]
             for r in s["runs"]]) + f"\n\nFitted exponents (time ~ N^a): {s.get('exponents')}")
        if "rerun_machine" in s:
            parts.append("Rerun times re-measured with `bench/bench_scaling.py --rerun-only` (after reruns stopped "
                         "loading torch and open3d): " + machine_line({"machine": s["rerun_machine"]}).strip("_") + ".")
        for r in s["runs"]:
            if "verify_local_vs_dask" in r:
                v = r["verify_local_vs_dask"]
                parts.append(f"Verify stage at N = {r['frames']} ({v['pairs']} pairs): local 2 processes "
                             f"{v['local']['pairs_per_s']} pairs/s, dask LocalCluster 2 workers {v['dask']['pairs_per_s']} pairs/s.")
    if (t := load("train")):
        parts.append("### Training epoch (N = 2000)\n" + machine_line(t) + "\n\n" + table(
            ["modality", "input", "s / epoch", "frames/s", "embed s", "peak RSS MB"],
            [[r["modality"], "x".join(map(str, r["input_shape"])), r["seconds_per_epoch"], r["train_frames_per_s"],
              r["embed_seconds"], r["peak_rss_mb"]] for r in t["results"]]))
    if (e := load("expand")):
        parts.append("### Expansion (faiss, D = 256)\n" + machine_line(e) + "\n\n" + table(
            ["N", "index", "seconds", "peak RSS MB"],
            [[r["frames"], r["index"], r["seconds"], r["peak_rss_mb"]] for r in e["runs"]]))
    if (d := load("icp")):
        parts.append("### LiDAR verification (Scan Context yaw seeds + point-to-plane ICP)\n" + machine_line(d) + "\n\n"
                     + table(["data", "voxel m", "points / cloud", "pairs/s 1 process", "pairs/s 2 processes",
                              "CPU ms / pair", "cores busy, 1 process"],
                             [[r["data"].split(" (")[0], r["voxel_m"],
                               f"{r['points_per_cloud']['min']}-{r['points_per_cloud']['max']}",
                               r["single_thread"]["pairs_per_s"], r["joblib_2_processes"]["pairs_per_s"],
                               r["single_thread"]["cpu_ms_per_pair_median"],
                               r["single_thread"].get("cores_busy")] for r in d["runs"]]))
    if (d := load("ransac")):
        parts.append("### Panorama verification (ORB + RANSAC on bearings)\n" + machine_line(d) + "\n\n" + table(
            ["image", "keypoints", "pairs/s 1 process", "pairs/s 2 processes", "keypoint ms / frame"],
            [["x".join(map(str, d["image"])), d["features_requested"], d["one_core"]["pairs_per_s_wall"],
              d["two_processes"]["pairs_per_s_wall"], d["keypoint_ms_per_frame"]]]))
    if (b := load("rosbag")):
        parts.append("### Reading ROS bags (KITTI-size PointCloud2 at 10 Hz + Odometry at 50 Hz, one core, "
                     "`python bench/bench_rosbag.py`)\n" + machine_line(b) + "\n\n" + table(
                         ["format", "frames", "log GB", "open s", "frames/s decoded", "frames/s with open",
                          "peak RSS MB"],
                         [[r["format"], r["frames"], r["log_gb"], r["open_s"], r["frames_per_s"],
                           r["frames_per_s_with_open"], r["peak_rss_mb"]] for r in b["rows"]]))
    if (sp := load("spacing")):
        chosen = [r for r in sp["rows"] if r["min_spacing_m"] in (0.0, 0.5, 1.0)]
        parts.append(f"### Frame spacing on real trajectories (window of {sp['window']} frames, "
                     "`python bench/bench_spacing.py`)\n" + machine_line(sp) + "\n\n" + table(
                         ["trajectory", "min_spacing m", "min_turn deg", "frames kept", "standing share",
                          "median step m", "median window m", "p90 window m", "windows < 1 m", "steps > 45 deg"],
                         [[r["trajectory"], r["min_spacing_m"], r.get("min_turn_deg", 0.0), f"{r['kept']} / {r['frames']}",
                           r["standing_share"], r["median_step_m"], r["median_window_m"], r["p90_window_m"],
                           r["windows_under_1m"], r.get("steps_over_45deg", "-")] for r in chosen]))
    if (p := load("profile")):
        parts.append(f"### Profile of a full run (N = {p['frames']}, cProfile, {p['workers']} worker: serial cost, "
                     "`python bench/profile_run.py`)\n" + machine_line(p) + "\n\n" + table(
                         ["stage", "seconds"], [[k, v] for k, v in sorted(p["stages"].items(), key=lambda kv: -kv[1])])
                     + "\n\n" + table(["function (self time)", "calls", "seconds", "share"],
                                       [[r["function"].replace("|", "/")[:70], r["calls"], r["self_s"], r["share"]]
                                        for r in p["top_self"][:8]]))
    text = "\n\n".join(parts) + "\n"
    (RESULTS / "tables.md").write_text(text)
    readme = RESULTS.parents[1] / "README.md"
    start, end = "<!-- bench:start -->", "<!-- bench:end -->"
    content = readme.read_text()
    if start in content and end in content:  # the README shows the latest tables
        head, rest = content.split(start, 1)
        readme.write_text(head + start + "\n" + text + rest[rest.index(end):])
    print(RESULTS / "tables.md")


if __name__ == "__main__":
    main()
