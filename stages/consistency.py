"""Consistency: the verified loop closures against the motion between them, in one robust pose graph.

Odometry is the dataset's own (CARMEN FLASER odometry, a generic layout's odometry.txt, a ROS bag's
nav_msgs/Odometry) or, without it, the chained registrations of consecutive frames that calibrate computed
(frame i from the nearest earlier frame whose registration succeeded). The graph (stages.geometry.posegraph)
is planar (Pose2) for 2D laser scans and panoramas, 6-DoF (Pose3) for 3D LiDAR; panorama closures carry no
metric translation and constrain the heading only. Writes per closure consistent true / false and the
odometry and optimised trajectories; export applies them."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stages.geometry.posegraph import ate_rigid, check_closures, noise_from, relative_to_first
from stages.io.odometry import equals_ground_truth, odometry_of, planar_scans, predicted_steps
from stages.learning.labels import accepted_closures, load_labels

VERSION = 6  # 2: 3D LiDAR registrations below consistency.odometry_min_fitness are no odometry;
# 3: auto skips a dataset odometry that equals the ground truth; 4: closures to a frame alone in its odometry
# segment are not consistent (unchecked); 5: planar gaps get a loose step prior (posegraph.PLANAR_GAP_SIGMA_T);
# 6: predicted planar steps a guess's noise (posegraph.PREDICTED_STEP_SIGMA_T)
SECTIONS = ("consistency",)
CLOSURES_SCHEMA = pa.schema([("src", pa.int64()), ("dst", pa.int64()), ("consistent", pa.bool_()),
                             ("pcm_kept", pa.bool_()), ("gnc_weight", pa.float64())])


def graph_inputs(cfg: dict, inputs: dict[str, Path]) -> dict:
    """What the check takes, from the stage's inputs (frames, calibration, labels): the odometry, its source
    and gaps, the runs, the accepted closures (src, dst, relative poses), dof and whether the closures
    constrain the heading only (panoramas)."""
    frames_dir = inputs["frames"]
    meta = json.loads((frames_dir / "meta.json").read_text())
    runs = pq.read_table(frames_dir / "frames.parquet", columns=["run"]).column("run").to_numpy().astype(np.int64)
    odometry, source, gaps = odometry_of(cfg["odometry"], frames_dir, inputs.get("calibration"), runs,
                                         cfg["odometry_min_fitness"])
    src, dst, relative = accepted_closures(load_labels(inputs["labels"])[1])
    panorama = meta["modality"] == "panorama"
    return {"odometry": odometry, "source": source, "gaps": gaps, "runs": runs, "src": src, "dst": dst,
            "guessed": predicted_steps(source, inputs.get("calibration"), len(runs)),
            "relative": relative, "dof": 3 if panorama or planar_scans(frames_dir) else 6, "panorama": panorama}


def check(cfg: dict, graph: dict, **options):
    """check_closures on graph_inputs' values with the stage's settings (options: check_closures' others)."""
    return check_closures(graph["odometry"], graph["src"], graph["dst"], graph["relative"], noise=noise_from(cfg),
                          dof=graph["dof"], method=cfg["method"],
                          rotation_only=np.full(len(graph["src"]), graph["panorama"]),
                          probability=cfg["probability"], runs=graph["runs"], weak_steps=graph["gaps"][1:],
                          guessed_steps=None if graph["guessed"] is None else graph["guessed"][1:], **options)


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    cfg = conf["consistency"]
    frames_dir = inputs["frames"]
    graph = graph_inputs(cfg, inputs)
    odometry, source, gaps, src, dst = (graph[k] for k in ("odometry", "source", "gaps", "src", "dst"))
    panorama, dof = graph["panorama"], graph["dof"]
    result = check(cfg, graph)
    pq.write_table(pa.table({"src": src, "dst": dst, "consistent": result.consistent, "pcm_kept": result.pcm_kept,
                             "gnc_weight": result.gnc_weight}, schema=CLOSURES_SCHEMA), out / "closures.parquet")
    np.save(out / "odometry.npy", odometry)
    np.save(out / "optimized.npy", relative_to_first(result.poses))
    summary = {"odometry": source, "dof": dof, "frames_without_registration": int(gaps.sum()),
               "closures": int(len(src)), "consistent": int(result.consistent.sum()),
               "rejected": int((~result.consistent).sum()), "unchecked_floating_frame": int(result.unchecked.sum()),
               "method": cfg["method"],
               "seconds": {k: round(v, 3) for k, v in result.seconds.items()}}
    if panorama:
        env.log.info("consistency: panorama closures constrain the heading only (no metric translation)")
    if len(src) >= 10 and result.consistent.mean() < 0.5:
        env.log.warning("consistency: %d of %d verified closures rejected: either verification let many wrong "
                        "ones through or the odometry (%s) drifts too far for the check to judge them",
                        int((~result.consistent).sum()), len(src), source)
    if source == "registrations" and gaps.any():
        env.log.warning("consistency: %d of %d frames have no successful registration to an earlier frame; "
                        "the odometry repeats the previous pose there", int(gaps.sum()), len(gaps))
    gt_file = frames_dir / "poses.npy"
    if gt_file.is_file():  # with ground truth: how far each trajectory is from it (rigid alignment, no scale)
        gt = np.load(gt_file)
        summary["ate_odometry_m"] = round(ate_rigid(odometry, gt), 4)
        summary["ate_optimized_m"] = round(ate_rigid(result.poses, gt), 4)
        if source == "dataset" and equals_ground_truth(odometry, gt):
            summary["odometry_equals_ground_truth"] = True
            env.log.warning("consistency: the dataset's odometry is its ground-truth trajectory (a corrected "
                            "log?): the check is only as independent as that")
    if cfg["odometry"] == "auto" and source == "registrations" and (frames_dir / "odometry.npy").is_file():
        summary["dataset_odometry_skipped"] = "equals the ground truth"
        env.log.info("consistency: the dataset's odometry equals its ground-truth poses (a corrected log?): "
                     "using the chained registrations instead (consistency.odometry = dataset to use it)")
    # the file holds results only: timings go to the manifest (the returned summary), so the entry is
    # bit-identical wherever it ran (local or dask, killed and resumed)
    (out / "summary.json").write_text(json.dumps({k: v for k, v in summary.items() if k != "seconds"}, indent=2))
    return summary
