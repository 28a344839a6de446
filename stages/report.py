"""Report (every run, with or without ground truth): one self-contained HTML page, report.html.

The trajectory (the consistency stage's optimised one, else its odometry, else the ground truth) with the
verified closures, consistent and rejected; a frame x frame image of the edges; verification scores against
their thresholds; edges per epoch; stage times from the cache manifests; twelve closures drawn (the six
best and six worst accepted by score); dropped and unverifiable frames with their reasons. With ground
truth it adds the evaluate stage's metrics and figures (and copies its metrics.json next to the page)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

VERSION = 2  # 2: the empirical null beside the verification scores
SECTIONS = ()
STAGE_ROLE = "stage:"  # inputs "stage:<node id>": every node of the run, for its manifest (seconds, summary)
CLOSURES_SHOWN = 6  # best and worst each


def _pairs(table) -> np.ndarray:
    return np.stack([table.column("src").to_numpy(), table.column("dst").to_numpy()], axis=1).reshape(-1, 2)


def _manifests(inputs: dict[str, Path]) -> list[dict]:
    out = []
    for role, entry in inputs.items():
        if role.startswith(STAGE_ROLE) and (entry / "manifest.json").is_file():
            m = json.loads((entry / "manifest.json").read_text())
            out.append({"node": role[len(STAGE_ROLE):], "stage": m.get("stage"), "epoch": m.get("epoch"),
                        "seconds": float(m.get("seconds", 0.0)), "summary": m.get("summary", {})})
    return out


def _trajectory(inputs: dict[str, Path]) -> tuple[np.ndarray | None, str]:
    cons = inputs.get("consistency")
    if cons is not None and (cons / "optimized.npy").is_file():
        return np.load(cons / "optimized.npy")[:, :3, 3], "optimised (consistency stage)"
    if cons is not None and (cons / "odometry.npy").is_file():
        return np.load(cons / "odometry.npy")[:, :3, 3], "odometry"
    gt = inputs["frames"] / "poses.npy"
    if gt.is_file():
        return np.load(gt)[:, :3, 3], "ground truth (no consistency stage in this run)"
    return None, "none: no consistency stage and no ground-truth poses"


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    from stages.evaluation import report, run_figures

    frames_dir = inputs["frames"]
    meta = json.loads((frames_dir / "meta.json").read_text())
    n = int(meta["frames"])
    edges = pq.read_table(inputs["export"] / "export" / "edges.parquet")
    kind = edges.column("kind")
    verified = edges.filter(pc.equal(kind, "verified"))
    consistent = verified.column("consistent")
    kept = _pairs(verified.filter(pc.fill_null(pc.equal(consistent, True), False)))
    rejected = _pairs(verified.filter(pc.fill_null(pc.equal(consistent, False), False)))
    unchecked = _pairs(verified.filter(pc.is_null(consistent)))
    decisions = pq.read_table(inputs["labels"] / "decisions.parquet") if "labels" in inputs else None
    manifests = _manifests(inputs)
    sections = []

    positions, trajectory_name = _trajectory(inputs)
    overview = {"dataset": env.dataset.name, "modality": meta["modality"], "variant": env.variant,
                "frames": n, "input frames": meta.get("input_frames", n),
                "ground-truth poses": bool(meta.get("has_poses")), "trajectory drawn": trajectory_name,
                "verified closures": int(verified.num_rows), "consistent": len(kept),
                "rejected by consistency": len(rejected), "not checked": len(unchecked)}
    cons = next((m["summary"] for m in manifests if m["stage"] == "consistency"), None)
    if cons:
        overview.update({"odometry": cons.get("odometry"), "pose graph DoF": cons.get("dof")})
        for key in ("ate_odometry_m", "ate_optimized_m"):
            if key in cons:
                overview[key.replace("_m", " [m]").replace("_", " ")] = cons[key]
    images = []
    if positions is not None:
        images.append((run_figures.plot_trajectory_closures(
            out / "trajectory_closures.png", positions, kept, rejected, unchecked,
            f"{trajectory_name}: verified closures"), "trajectory with the verified closures: green consistent, "
                                                     "red rejected by the consistency stage, blue not checked"))
    tables = [("run", [{"": k, "value": v} for k, v in overview.items()])]
    if meta.get("sensor_settings"):
        tables.append(("settings from the data (ingest measured the scans; 2D laser settings derived from them, "
                       "keys set by the user win)", _sensor_rows(meta["sensor_settings"])))
    sections.append({"heading": "Overview", "images": images, "tables": tables})

    matrix = {"temporal": _pairs(edges.filter(pc.equal(kind, "temporal"))), "verified": kept if len(
        unchecked) == 0 else np.concatenate([kept, unchecked]), "consistency rejected": rejected}
    if decisions is not None and decisions.num_rows:
        matrix["verification rejected"] = _pairs(decisions.filter(pc.invert(decisions.column("accepted"))))
    sections.append({"heading": "Edges, frame x frame", "images": [(run_figures.plot_edge_matrix(
        out / "edge_matrix.png", n, matrix, "edges"), "temporal edges, candidates verification rejected, "
                                                      "verified closures and those the consistency stage rejected")]})
    sections.append(_scores_section(out, frames_dir, inputs, decisions))
    sections.append(_epochs_section(out, manifests, decisions, edges))
    sections.append(_closures_section(out, env, meta, frames_dir, decisions, verified))
    sections.append(_problems_section(frames_dir, manifests))
    if "evaluate" in inputs:
        sections.append(_evaluation_section(inputs["evaluate"], out))
    report.write_sections_report(out / "report.html", f"tfvpr-pipeline report: {env.dataset.name} ({env.variant})",
                                 sections)
    return {"sections": len(sections), "images": sum(len(s.get("images", ())) for s in sections),
            "with_ground_truth": "evaluate" in inputs}


SENSOR_KEYS = {  # ingest's sensor_settings -> what the report calls them
    "scans_measured": "scans measured", "median_range": "median range [m]", "p95_range": "95th-percentile range [m]",
    "max_range": "max range [m]", "points_per_scan": "points per scan (median)", "extent": "scan extent [m]",
    "planar": "planar (2D laser)", "voxel": "verification voxel [m]", "normal_radius": "normal radius [m]",
    "max_correspondence": "ICP correspondence distance [m]", "min_points": "minimum points",
    "points_after_voxel": "points after the voxel (median)", "network_max_range": "network range normalisation [m]",
    "grid_resolution": "correlative grid resolution [m]", "likelihood_sigma": "likelihood sigma [m]",
    "reach": "query points used within [m]"}


def _sensor_rows(sensor: dict) -> list[dict]:
    return [{"": SENSOR_KEYS.get(k, k), "value": round(v, 3) if isinstance(v, float) else v}
            for k, v in sensor.items()]


def _scores_section(out: Path, frames_dir: Path, inputs: dict, decisions) -> dict:
    from stages.evaluation import run_figures

    planar = json.loads((frames_dir / "meta.json").read_text()).get("modality") == "panorama"
    groups = []
    if decisions is not None and decisions.num_rows:
        d = decisions
        groups.append(("candidate pairs (verify, all epochs)", d.column("score").to_numpy(zero_copy_only=False),
                       d.column("threshold").to_numpy(zero_copy_only=False),
                       d.column("accepted").to_numpy(zero_copy_only=False)))
    calibration = inputs.get("calibration")
    if calibration is not None and (calibration / "temporal_checks.parquet").is_file():
        from stages.geometry.link_reasons import is_bridged

        t = pq.read_table(calibration / "temporal_checks.parquet")
        registered = t.column("ok").to_numpy(zero_copy_only=False)
        if "reason" in t.schema.names:  # a bridged link is a guess where the registration failed
            registered = registered & ~is_bridged(t)
        groups.append(("temporal pairs (calibrate)", t.column("score").to_numpy(zero_copy_only=False),
                       np.zeros(0), registered))
    notes = ["Thresholds are per pair (from the two frames' calibration); the lines mark their median and "
             "5-95 % range. Temporal pairs are what the paper's eps_i comes from (ok = registered)."]
    manifest = calibration / "manifest.json" if calibration is not None else None
    rule = json.loads(manifest.read_text())["summary"].get("threshold_rule") if manifest and manifest.is_file() else None
    if rule == "null" and (calibration / "null_scores.npy").is_file():
        null = np.load(calibration / "null_scores.npy")
        threshold = float(np.nanmedian(np.load(calibration / "eps.npy")))
        groups.append(("empirical null (calibrate)", null, np.array([threshold]), null >= threshold))
        notes.append(f"verify.threshold_rule = null: the threshold ({threshold:.3g}) is set from {len(null)} "
                     "null pairs, which no rigid motion explains, so that about verify.false_accept_rate of "
                     "them pass (accepted = would pass; LiDAR: through a normal fitted to them, see the README).")
    score = "inliers" if planar else "score (fitness)"
    return {"heading": "Verification scores", "notes": notes, "images": [
        (run_figures.plot_score_histograms(out / "scores.png", groups, score), "scores against the thresholds")]}


def _epochs_section(out: Path, manifests: list[dict], decisions, edges) -> dict:
    from stages.evaluation import run_figures

    rows = []
    epochs = sorted({m["epoch"] for m in manifests if m["stage"] == "verify" and m["epoch"] is not None})
    series = {"candidates": [], "accepted": [], "rejected": []}
    for e in epochs:
        if decisions is not None and "epoch" in decisions.column_names:
            sel = decisions.filter(pc.equal(decisions.column("epoch"), e))
            acc = int(pc.sum(sel.column("accepted")).as_py() or 0)
            cand, rej = sel.num_rows, sel.num_rows - acc
        else:
            summary = next(m["summary"] for m in manifests if m["stage"] == "verify" and m["epoch"] == e)
            cand, acc = int(summary.get("pairs", 0)), int(summary.get("accepted", 0))
            rej = cand - acc
        for key, value in zip(series, (cand, acc, rej)):
            series[key].append(value)
        rows.append({"epoch": e, "candidates": cand, "accepted": acc, "rejected": rej})
    kinds = edges.column("kind").to_numpy(zero_copy_only=False)
    per_kind = [{"kind": k, "edges": int((kinds == k).sum())} for k in ("temporal", "verified", "retrieved")]
    times = [m for m in manifests]
    figures = [(run_figures.plot_edges_per_epoch(out / "edges_per_epoch.png", epochs, series,
                                                 "verified pairs per epoch"), "candidate pairs per epoch"),
               (run_figures.plot_stage_times(out / "stage_times.png", [m["node"] for m in times],
                                             [m["seconds"] for m in times],
                                             f"stage times (total {sum(m['seconds'] for m in times):.1f} s)"),
                "seconds per stage (cache manifests; a reused entry shows the time it took when it ran)")]
    return {"heading": "Edges per stage and epoch, stage times", "images": figures,
            "tables": [("per epoch", rows), ("edges in export/edges.parquet", per_kind),
                       ("stage times", [{"node": m["node"], "seconds": m["seconds"]} for m in times])]}


def _closures_section(out: Path, env, meta: dict, frames_dir: Path, decisions, verified) -> dict:
    from stages.evaluation import closure_views

    heading = "Closures: the best and worst accepted by score"
    if decisions is None or not decisions.num_rows:
        return {"heading": heading, "notes": ["no verified closures in this run"]}
    acc = decisions.filter(decisions.column("accepted"))
    if not acc.num_rows:
        return {"heading": heading, "notes": ["verification accepted no closure"]}
    score = np.nan_to_num(acc.column("score").to_numpy(zero_copy_only=False), nan=-np.inf)
    order = np.argsort(-score, kind="stable")
    chosen = list(order[:CLOSURES_SHOWN]) + [i for i in order[::-1][:CLOSURES_SHOWN][::-1]
                                              if i not in set(order[:CLOSURES_SHOWN])]
    src, dst = acc.column("src").to_numpy(), acc.column("dst").to_numpy()
    thr = acc.column("threshold").to_numpy(zero_copy_only=False)
    poses = np.array(acc.column("relative_pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    best = set(order[:CLOSURES_SHOWN].tolist())
    verdict = {(int(a), int(b)): c for a, b, c in zip(*(verified.column(k).to_pylist() for k in
                                                        ("src", "dst", "consistent")))}
    said = {True: ", consistent", False: ", REJECTED", None: ""}
    items = [{"a": int(src[i]), "b": int(dst[i]), "relative_pose": poses[i], "good": i in best,
              "label": f"{'best' if i in best else 'worst'}{said[verdict.get((int(src[i]), int(dst[i])))]}\n"
                       f"score {score[i]:.3g} (threshold {thr[i]:.3g})"}
             for i in chosen]
    if meta["modality"] == "panorama":
        _add_keypoints(items, env, meta, frames_dir)
        image = closure_views.plot_keypoint_matches(out / "closures.png", items, heading)
        caption = ("matched ORB keypoints (mutual ratio test); verification's RANSAC keeps a subset. "
                   "Green titles: best by inliers, red: worst")
    else:
        offsets = np.load(frames_dir / "verify_offsets.npy")
        xyz = np.memmap(frames_dir / "verify_xyz.f32", dtype=np.float32, mode="r").reshape(-1, 3)
        for item in items:
            item["cloud_a"] = np.array(xyz[offsets[item["a"]]:offsets[item["a"] + 1]])
            item["cloud_b"] = np.array(xyz[offsets[item["b"]]:offsets[item["b"] + 1]])
        image = closure_views.plot_cloud_overlays(out / "closures.png", items, heading)
        caption = ("verification clouds from above: the first frame's blue, the second's orange, moved into "
                   "the first's frame by the edge's relative pose. Green titles: best by score, red: worst; REJECTED: "
                   "by the consistency stage")
    return {"heading": heading, "images": [(image, caption)]}


def _add_keypoints(items: list[dict], env, meta: dict, frames_dir: Path) -> None:
    from stages.geometry.orb import match_descriptors
    from stages.io.dataset import load_frame

    offsets = np.load(frames_dir / "kp_offsets.npy")
    kp_xy = np.memmap(frames_dir / "kp_xy.f32", dtype=np.float32, mode="r").reshape(-1, 2)
    kp_desc = np.memmap(frames_dir / "kp_desc.u8", dtype=np.uint8, mode="r").reshape(-1, 32)
    source_index = pq.read_table(frames_dir / "frames.parquet", columns=["frame"]).column("frame").to_numpy()
    gray_w, gray_h = meta.get("gray_size") or (None, None)
    for item in items:
        sides = {}
        for side in ("a", "b"):
            i = item[side]
            image = load_frame(env.dataset, int(source_index[i]))
            scale = np.array([image.shape[1] / (gray_w or image.shape[1]), image.shape[0] / (gray_h or image.shape[0])])
            sides[side] = (image, np.array(kp_xy[offsets[i]:offsets[i + 1]]) * scale,
                           np.array(kp_desc[offsets[i]:offsets[i + 1]]))
        idx_a, idx_b = match_descriptors(sides["a"][2], sides["b"][2])
        item.update(image_a=sides["a"][0], image_b=sides["b"][0], uv_a=sides["a"][1][idx_a],
                    uv_b=sides["b"][1][idx_b] * [sides["a"][0].shape[1] / sides["b"][0].shape[1], 1.0])


def _problems_section(frames_dir: Path, manifests: list[dict]) -> dict:
    rows = []
    dropped_file = frames_dir / "report" / "dropped_frames.json"
    dropped = json.loads(dropped_file.read_text()) if dropped_file.is_file() else []
    rows.extend({"stage": "ingest", "what": f"frame {d.get('frame')} dropped ({d.get('source')})",
                 "reason": d.get("reason"), "count": 1} for d in dropped)
    for m in manifests:
        summary = m["summary"]
        for key in ("failures", "unscorable"):
            for reason, count in (summary.get(key) or {}).items():
                rows.append({"stage": m["node"], "what": "pairs " + ("not registered" if key == "failures"
                                                                    else "unscorable"),
                             "reason": reason, "count": count})
        for key in ("frames_uncalibrated", "frames_unverifiable", "frames_without_registration"):
            if summary.get(key):
                rows.append({"stage": m["node"], "what": key.replace("_", " "), "reason": "", "count": summary[key]})
    notes = [] if rows else ["no frame was dropped and every pair could be scored"]
    return {"heading": "Dropped and unverifiable frames", "notes": notes,
            "tables": [("problems", rows)] if rows else []}


def _evaluation_section(evaluate_dir: Path, out: Path) -> dict:
    """The evaluate stage's metrics and figures (ground truth); its metrics.json is copied next to the page."""
    from stages.evaluation.report import _metrics_tables

    metrics = json.loads((evaluate_dir / "metrics.json").read_text())
    shutil.copyfile(evaluate_dir / "metrics.json", out / "metrics.json")
    tables = _metrics_tables({"final": metrics["final"]})
    tables += [("per epoch", metrics.get("per_epoch", [])),
               ("edges against ground truth", [{"kind": k, **v} for k, v in metrics.get("edges", {}).items()]),
               ("revisit coverage", [{"edges": k, **v} for k, v in metrics.get("revisit_coverage", {}).items()])]
    if metrics.get("trajectory"):
        tables.append(("trajectory ATE (m, rigid alignment, no scale)", [metrics["trajectory"]]))
    images = [(p, p.stem.replace("_", " ")) for p in sorted(evaluate_dir.glob("*.png"))]
    return {"heading": "Against ground truth", "tables": tables, "images": images}
