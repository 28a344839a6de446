"""Typed configuration models. Every parameter, its default and its one-line meaning live here;
`pipeline.toml` at the repository root is rendered from these models (a test keeps it in sync)."""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

VARIANTS = ("tfvpr", "sptm", "sptm+a", "sptm+f", "supervised", "scancontext", "vlad")
# training-free baselines: a fixed descriptor replaces the trained network (one describe pass, no epochs)
TRAINING_FREE = {"scancontext": "lidar", "vlad": "panorama"}
BASELINE_KEY_PREFIX = {"scancontext": "sc_", "vlad": "vlad_"}  # which [baseline] keys belong to which variant


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class RunConfig(Section):
    seed: int = Field(0, description="seed of every random choice (sampling, init, augmentation)")
    epochs: int = Field(5, ge=1, description="training epochs E (train -> expand -> verify -> merge per epoch); 5: "
                        "every LiDAR and 2D laser bench case still gained from epochs 4 and 5")
    variant: Literal["tfvpr", "sptm", "sptm+a", "sptm+f", "supervised", "scancontext", "vlad"] = Field(
        "tfvpr", description="preset: tfvpr = sptm+a+f; supervised uses ground-truth poses (upper bound); "
        "scancontext (LiDAR / 2D laser) and vlad (panoramas) are training-free baselines")
    executor: Literal["local", "dask"] = Field("local", description="where ingest and verify work runs")
    scheduler: str = Field("", description="dask scheduler address (tcp://host:8786); empty = a LocalCluster")
    workers: int = Field(2, ge=1, description="parallel worker processes (local) or LocalCluster workers")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="torch device; auto = cuda when available")
    torch_threads: int = Field(2, ge=1, description="torch intra-op threads in the main process")


class IngestConfig(Section):
    topic: str = Field("", description="ROS bag: the sensor topic to read (PointCloud2, LaserScan, Image or "
                                        "CompressedImage); empty = the log's only one (--topic)")
    odom_topic: str = Field("", description="ROS bag: the nav_msgs/Odometry topic; empty = the log's only one "
                                             "(--odom-topic)")
    min_spacing: float = Field(
        0.5, ge=0, description="metres; a frame is kept only this far from the last kept one by the dataset's own "
                               "odometry (never ground truth), before anything else reads it; 0 = off; a dataset "
                               "without odometry: no effect")
    min_turn: float = Field(
        20.0, ge=0, le=180, description="degrees; a frame closer than min_spacing is kept all the same when the "
                                        "odometry turned this much since the last kept one (a robot turning on "
                                        "the spot: two 180-degree scans 90 degrees apart share half their view); "
                                        "0 = off (README: frames kept at turns)")
    min_interval: float = Field(
        0.0, ge=0, description="seconds; a frame is kept only this long after the last kept one; 0 = off")
    on_bad_frame: Literal["error", "skip"] = Field(
        "error", description="a corrupt frame stops the run (error) or is dropped and recorded (skip)")
    lidar_points: int = Field(1024, ge=16, description="points per cloud fed to the network")
    min_range: float = Field(1.0, ge=0, description="metres; closer returns (the vehicle itself) are dropped")
    max_range: float = Field(50.0, gt=0, description="metres; farther returns are dropped, clouds scaled by 1/max_range")
    verify_voxel: float = Field(0.75, gt=0, description="metres; voxel of the downsampled cloud used by ICP")
    planar_voxel: float = Field(0.0, ge=0, description="metres; voxel of 2D laser scans (replaces verify_voxel "
                                "and normal_radius there); 0 = from the data: 1 % of the 95th-percentile range")
    normal_radius: float = Field(2.0, gt=0, description="metres; neighbourhood radius of normal estimation")
    normal_max_nn: int = Field(20, ge=3, description="max neighbours of normal estimation")
    polar_rings: int = Field(24, ge=2, description="polar backbone input: rings (equal range steps from min_range "
                             "to max_range)")
    polar_sectors: int = Field(60, ge=4, description="polar backbone input: sectors (a turn by 360 / sectors "
                               "degrees is a column shift)")
    sc_rings: int = Field(20, ge=2, description="Scan Context rings (yaw estimate before ICP)")
    sc_sectors: int = Field(60, ge=4, description="Scan Context sectors (yaw resolution = 360 / sectors)")
    panorama_height: int = Field(64, ge=8, description="pixels; network input height of panoramas")
    panorama_width: int = Field(256, ge=16, description="pixels; network input width (= azimuth) of panoramas")
    gray_width: int = Field(512, ge=64, description="pixels; width of the grayscale panorama used for keypoints")
    orb_features: int = Field(1000, ge=10, description="ORB keypoints per panorama")
    panorama_vertical_fov_deg: float = Field(
        0.0, ge=0, le=180, description="0 = dataset.toml [sensor] fov_vertical_deg, else 180 (full equirectangular)")
    chunk_frames: int = Field(64, ge=1, description="frames per parallel ingest task")


class TemporalConfig(Section):
    source: Literal["temporal", "ground_truth"] = Field(
        "temporal", description="where initial labels come from (ground_truth only for the supervised variant)")
    window: int = Field(5, ge=1, description="n: positives are frames with 0 < |i-j| <= n (same run)")
    negative_factor: float = Field(2.0, ge=1, description="k: negatives are frames with |i-j| > k*n (or another run)")
    positive_radius: float = Field(3.0, gt=0, description="metres; supervised positives are within this GT distance")
    negative_radius: float = Field(10.0, gt=0, description="metres; supervised negatives are beyond this GT distance")

    @model_validator(mode="after")
    def _radii(self):
        if self.negative_radius < self.positive_radius:
            raise ValueError("negative_radius must be >= positive_radius")
        return self


class NetConfig(Section):
    out_dim: int = Field(256, ge=8, description="descriptor dimension D")
    clusters: int = Field(16, ge=2, description="NetVLAD clusters (pointnetvlad, bev, and net.pooling = netvlad)")
    point_widths: list[int] = Field([32, 64, 128], min_length=1, description="PointNet per-point MLP widths")
    image_widths: list[int] = Field([16, 32, 64, 128], min_length=1, description="panorama CNN channel widths")
    backbone: Literal["polar", "bev", "pointnetvlad"] = Field(
        "polar", description="LiDAR / 2D laser: polar = the panoramas' circular CNN (pooled by net.pooling) on a "
        "rings x sectors polar image of each scan (exactly invariant to a turn by whole sectors); bev = a C4 "
        "rotation-equivariant CNN + NetVLAD on a bird's-eye-view image (exactly invariant to quarter turns; equal "
        "cells, so a sideways offset is a shift of the image); pointnetvlad = PointNetVLAD on points (with "
        "yaw_orbit)")
    polar_widths: list[int] = Field([16, 32, 64, 128], min_length=1, description="polar backbone CNN channel widths")
    polar_shift_m: float = Field(0.0, ge=0, description="metres; polar backbone, with train.augment: each image "
                                 "also moves by up to this far in a random direction (resampled from the polar "
                                 "cells; the other lane of a road is 2-4 m across); 0 = turns only")
    pooling: Literal["netvlad", "fourier"] = Field(
        "fourier", description="polar backbone and panoramas: how the circular CNN's feature map becomes one "
        "descriptor; fourier = the magnitudes of the first 16 terms of its DFT around the azimuth per channel and "
        "row (as DiSCO: invariant to any turn, keeps the layout around the sensor); netvlad = NetVLAD over all "
        "cells in any order (before issue 13's fourier pooling)")
    rerank_shortlist: int = Field(
        50, ge=0, description="polar backbone and panoramas: the learned descriptor's nearest this many frames are "
        "re-ranked by the shift-aligned distance of the CNN feature maps (1 - their best correlation over turns, "
        "Scan Context's column shift on learned features; stages/retrieval/aligned.py), in expand, tau_i and "
        "evaluate alike; 0 = plain L2 between descriptors (the paper)")
    rerank_frequencies: int = Field(16, ge=1, description="aligned re-ranking: azimuth DFT terms kept per feature "
                                    "row (memory per frame: rows x channels x this complex numbers)")
    bev_widths: list[int] = Field([8, 16, 32, 64], min_length=1, description="bev backbone: C4 group-convolution "
                                  "widths (each x 4 orientations), a 2x2 max-pool between them")
    bev_cells: int = Field(64, ge=2, description="bev backbone input: cells per side of the square image (divisible "
                           "by 2 ** (len(bev_widths) - 1))")
    bev_radius: float = Field(40.0, gt=0, description="metres; bev backbone input: returns within this range, the "
                              "image spans +- this (cell = 2 radius / bev_cells)")
    bev_shift_m: float = Field(3.0, ge=0, description="metres; bev backbone, with train.augment: each image also "
                               "steps by up to this far in a random direction (revisits on the other lane are 2-4 m "
                               "across); 0 = turns only")
    image_norm: Literal["dataset", "per_image"] = Field(
        "per_image", description="panoramas: per_image = each image's channels to zero mean and unit variance "
        "before the CNN (a change of exposure or white balance between visits then changes nothing); dataset = "
        "one fixed RGB mean and std for every image (before issue 13)")
    yaw_orbit: int = Field(1, ge=1, le=16, description="pointnetvlad: K > 1 pools the cloud turned by 360/K degree "
                           "steps as one point set (yaw invariance built in; K = 4 trains about 7x slower); 1 = plain "
                           "PointNetVLAD")


class TrainConfig(Section):
    margin: float = Field(0.2, gt=0, description="lazy triplet margin m (squared L2 distances)")
    lr: float = Field(3e-4, gt=0, description="Adam learning rate (the paper's 1e-4 trains too slowly for 5 "
                      "epochs: 3e-4 gave a higher Recall@1 on every bench case, README)")
    weight_decay: float = Field(1e-7, ge=0, description="Adam weight decay (paper default)")
    queries_per_batch: int = Field(16, ge=1, description="queries per batch; all tuples come from one forward")
    positives_per_query: int = Field(2, ge=1, description="positives drawn per query")
    negatives_per_query: int = Field(8, ge=1, description="negatives drawn per query (in-batch first)")
    augment: bool = Field(True, description="+A: random yaw (clouds) / circular roll (panoramas)")
    augment_light: float = Field(1.0, ge=0, le=2, description="panoramas, with augment: strength of the light and "
                                 "clutter augmentation (exposure, gamma, colour balance, cast shadows, occluding "
                                 "blobs; 1 = the ranges in stages/learning/photometric.py); 0 = roll only")
    passes: int = Field(2, ge=1, description="passes over the queries per epoch, each in a new random order (2: "
                        "with hard negatives, Recall@1 on reverse:2000 0.877 -> 0.941, README; the paper: 1)")
    hard_negatives: int = Field(2, ge=0, description="negatives per query drawn from its look-alike places "
                                "(hard_negative_source; from epoch 2), the rest as before; 0 = random negatives only "
                                "(the paper; Recall@1 on reverse:2000 0.801 against 0.877 with 2, README)")
    hard_negative_source: Literal["descriptors", "rejected"] = Field(
        "descriptors", description="look-alike places of a frame: descriptors = its hard_negative_pool nearest "
        "frames in the previous epoch's descriptors; rejected = the frames verification rejected it with; both "
        "leave out the temporal zone, the positives and the positives' temporal neighbours")
    hard_negative_pool: int = Field(10, ge=1, description="hard_negative_source descriptors: nearest frames kept")
    embed_batch: int = Field(64, ge=1, description="frames per forward when embedding the sequence")
    positives: Literal["any", "verified_first"] = Field(
        "verified_first", description="where a query's positives are drawn from: any = all of P_i (the paper); "
        "verified_first = its verified positives when it has any (the lazy triplet loss learns from the closest "
        "positive only, which is a temporal neighbour whenever one is drawn)")


class ExpandConfig(Section):
    enabled: bool = Field(True, description="+F: expand positives with verified feature neighbours")
    top_k: int = Field(20, ge=1, description="descriptor-space neighbours searched per frame")
    tau_rule: Literal["max", "min", "mean"] = Field(
        "max", description="tau_i from distances to temporal neighbours (max = authors' code, min = Eq. 3)")
    exact_max_frames: int = Field(50_000, ge=1, description="above this many frames faiss uses an HNSW index")
    chunk_frames: int = Field(4096, ge=1, description="queries per faiss search call (bounds memory)")
    max_candidates_per_frame: int = Field(10, ge=1, description="candidates kept per frame, nearest first")
    sources: list[Literal["learned", "training_free", "propagated"]] = Field(
        ["learned", "training_free", "propagated"], min_length=1, description="what proposes candidates: learned "
        "= the epoch's descriptor under tau_i (TF-VPR); training_free = also the top training_free_k neighbours of "
        "the modality's training-free descriptor (Scan Context for LiDAR / 2D laser, ORB-VLAD for panoramas); "
        "propagated = the frames around each closure verified in earlier epochs, paired by the odometry "
        "(LiDAR and 2D laser: panorama odometry has no metric scale); deduplicated, each verified pair records "
        "which proposed it")
    training_free_k: int = Field(5, ge=1, description="training_free source: neighbours per frame")
    propagation_window: int = Field(10, ge=1, description="propagated source: frames either side of a verified "
                                    "closure that are paired with the other visit")
    propagation_radius: float = Field(3.0, gt=0, description="propagated source: metres; a frame is paired with the "
                                      "other visit's frame the odometry puts nearest, when it is at most this far")
    propagation_seeds: Literal["consistent", "verified"] = Field(
        "consistent", description="propagated source: which closures seed it; consistent = those the robust pose "
        "graph of the consistency stage (its method and noise settings) keeps, checked each epoch, with both frames "
        "tied to a neighbour by the odometry (a frame between two failed registrations floats in that graph, so "
        "any closure to it passes); verified = "
        "every accepted closure (a wrong one then proposes its look-alike neighbours, and verify.prior_check "
        "accepts some: fhw, README)")
    learned_distance: Literal["reranked", "l2", "both"] = Field(
        "reranked", description="learned source, where the network's shortlist is re-ranked (net.rerank_shortlist): "
        "which distance tau_i and the neighbours are taken in; reranked = the shift-aligned one, l2 = between "
        "the descriptors (the paper), both = the union of the two candidate sets (each under its own tau_i)")


class VerifyConfig(Section):
    eps_rule: Literal["min", "mean", "median", "max"] = Field(
        "mean", description="eps_i from the scores of frame i against its temporal neighbours")
    eps_pair: Literal["min", "mean", "max"] = Field(
        "max", description="a pair (i, j) must beat this of eps_i and eps_j (max = both frames' standard)")
    max_correspondence: float = Field(1.0, gt=0, description="metres; ICP correspondence distance (fine pass)")
    icp_iterations: int = Field(30, ge=1, description="ICP iterations per pass")
    min_points: int = Field(50, ge=3, description="clouds with fewer points are rejected")
    min_fitness: float = Field(0.5, ge=0, le=1, description="absolute floor of ICP fitness")
    max_rmse: float = Field(0.5, gt=0, description="metres; ceiling of ICP inlier RMSE")
    max_translation: float = Field(2.9, gt=0, description="metres; LiDAR pairs are accepted when registered at "
                                   "most this far apart, a little inside the place radius (evaluate.radius, 3 m): "
                                   "at 3.0, 43 of the 231 pairs of reverse:2000 registered 2.9-3.0 m apart lay just "
                                   "beyond 3 m, registrations being good to about 2 cm (README)")
    ratio: float = Field(0.8, gt=0, lt=1, description="Lowe ratio test of keypoint matching")
    ransac_threshold_deg: float = Field(1.0, gt=0, description="degrees; angular epipolar inlier threshold")
    ransac_iterations: int = Field(500, ge=1, description="RANSAC iterations")
    min_inliers: int = Field(30, ge=1, description="absolute floor of RANSAC inliers")
    shard_pairs: int = Field(256, ge=1, description="pairs per parallel task; finished shards survive a kill")
    panorama_threshold: Literal["parallax", "tfvpr", "inliers"] = Field(
        "parallax", description="panoramas: parallax = eps_i or, below it, verify.panorama_min_inliers and views "
        "that move no more than the frames' temporal neighbours verify.panorama_parallax_lag frames apart (the "
        "rotation-compensated mean parallax of the inliers), or up to verify.panorama_parallax_slack times that "
        "for the closest pair of its frames (verify.panorama_pairs); tfvpr = the paper's eps_i alone, the mean "
        "inliers of the frame against its temporal neighbours (which share the light of the moment, so revisits "
        "under another light fall far below it: 4 % coverage on panorama-reverse:400); inliers = eps_i or, below "
        "it, verify.panorama_min_inliers and the best pair (most inliers) of its frames (README)")
    panorama_min_inliers: int = Field(60, ge=1, description="panoramas, panorama_threshold = parallax or inliers: "
                                      "RANSAC inliers a pair below eps_i needs")
    panorama_parallax_lag: int = Field(2, ge=1, description="panoramas: frames between the temporal neighbours "
                                       "whose parallax is a frame's reference (calibrate); a revisit passes "
                                       "panorama_threshold = parallax when it is about this many frames' travel "
                                       "away or less")
    panorama_parallax_slack: float = Field(1.5, ge=1.0, description="panoramas, panorama_threshold = parallax: "
                                           "a pair up to this many times the reference parallax passes when it "
                                           "is the closest (least parallax) pair of its frames "
                                           "(verify.panorama_pairs)")
    panorama_pairs: Literal["mutual", "either", "all"] = Field(
        "mutual", description="panoramas: which pairs below eps_i that pass panorama_min_inliers (and, with "
        "parallax, up to panorama_parallax_slack) are kept. A pair of images fixes no distance, so views 5-10 m "
        "along the street from a revisit pass an inlier test too; mutual = a pair that is the best (parallax: "
        "least parallax; inliers: most inliers) of both its frames, either = of one of them (more coverage, "
        "less precision), all = every one (README: Panoramas under changing light)")
    planar_matcher: Literal["correlative", "icp"] = Field(
        "correlative", description="2D laser scans: global correlative scan matching of local submaps "
        "(Olson 2009, Cartographer-style multi-resolution search over 360 degrees) or scan-to-scan ICP")
    threshold_rule: Literal["null", "tfvpr"] = Field(
        "null", description="2D laser correlative and LiDAR ICP checks: null = accept above the (1 - "
        "false_accept_rate) quantile of an empirical null (verify.null), one threshold per sequence; tfvpr = the "
        "paper's eps_i from temporal neighbours, which turns away revisits from the other lane (README). "
        "Panorama checks use verify.panorama_threshold")
    null: Literal["mirror", "far", "mirror-far"] = Field(
        "mirror", description="threshold_rule = null: mirror = submaps (2D) or scans (LiDAR) against mirror images "
        "of others, half of them temporal neighbours, half far apart in time (no rigid motion explains them; misses "
        "aliasing between look-alike rooms); mirror-far = only the far half (a lower 2D threshold: far more "
        "closures on corridor buildings, and more wrong ones for the consistency stage to reject; aces coverage "
        "23 -> 83 %, freiburg-campus verified edges 99.6 -> 89.6 % right, README); far = frames far apart in time "
        "as they are (holds the scene's aliasing, but also its true revisits, which raise the threshold)")
    false_accept_rate: float = Field(0.002, gt=0, lt=1, description="threshold_rule = null: share of null pairs "
                                     "allowed to pass (measured on CARMEN logs, bench/bench_pairs_carmen.py); "
                                     "2D laser: the null's empirical quantile; LiDAR: the quantile of a normal "
                                     "through the null's median and 97.5th percentile (its far tail holds too "
                                     "few pairs)")
    null_score: Literal["margin", "likelihood", "both"] = Field(
        "margin", description="threshold_rule = null: what a 2D laser pair must beat the null's (1 - "
        "false_accept_rate) quantile on: margin = mean likelihood at the found pose minus that at the best other "
        "pose; likelihood = the mean likelihood; both = each against its own quantile (more precise, fewer edges: "
        "on the CARMEN full runs 99.6-100 % correct but coverage 68 / 53 / 3 % on fhw / freiburg-campus / csail "
        "against 74 / 60 / 21 % for margin, see README)")
    null_pairs: int = Field(1000, ge=20, description="threshold_rule = null, 3D LiDAR: null pairs scored per "
                            "sequence (each is an ICP check; 2D laser uses planar_null_pairs)")
    planar_null_pairs: int = Field(3000, ge=20, description="threshold_rule = null, 2D laser: mirror-null pairs "
                                   "scored per sequence; the threshold is their empirical (1 - false_accept_rate) "
                                   "quantile, which rests on the 2 highest of 1,000 pairs (fhw 0.243 or 0.194 "
                                   "between samples) and on 6 of 3,000 (README)")
    prior_check: bool = Field(True, description="2D laser, threshold_rule = null: a pair whose relative pose the "
                              "propagation predicts (expand.sources \"propagated\": a closure and the odometry "
                              "around it) is also accepted when the matcher's pose agrees with the prediction "
                              "(prior_translation, prior_rotation_deg) and its likelihood reaches the null's (1 - "
                              "prior_false_accept_rate) quantile: the prediction, not the margin, rules out the "
                              "corridor slid along its axis")
    polish_poses: bool = Field(True, description="2D laser: every accepted pair's relative pose is refined at one "
                               "voxel's precision, slid along the direction the scans constrain least to where they "
                               "lie best on each other's lines, then point-to-line ICP at one voxel; kept when it fits "
                               "better (the search works at the likelihood field's width, which leaves poses 1-2 m "
                               "off along paths and corridors: freiburg-campus, README)")
    slide_window: float = Field(20.0, ge=0, description="metres; 2D laser: every accepted pair is searched again "
                                "over +- this, at headings within 5 degrees of its pose's, and rejected when a pose "
                                "farther than search_window from the other frame fits better by slide_margin: a "
                                "pair slid along a path or a corridor whose right pose lies beyond the search "
                                "(freiburg-campus: 11 closures 5-22 m apart in a run, all wrong, README); 0 (or up "
                                "to search_window) = off")
    slide_margin: float = Field(0.05, ge=0, description="slide_window: mean likelihood by which the pose beyond "
                                "the search window must fit better (CARMEN: the wrong pairs gain 0.06-0.2, right "
                                "ones at most 0.043)")
    graph_check: Literal["weak", "all", "off"] = Field(
        "all", description="2D laser: which pairs the robust pose graph of the odometry and the closures accepted "
        "so far (earlier epochs', this epoch's and these; the consistency stage's method and noise settings) must "
        "keep to be accepted. all = every pair that passes, and the weak ones: below the null's threshold, with a "
        "margin that passes the threshold of the null's far half alone (frames far apart in time, mirrored; "
        "lower where a mirrored neighbour still fits like a corridor: aces 0.28 against 0.40; threshold_rule = "
        "null, null = mirror, null_score = margin); weak = the weak ones only (the others as the matcher decides); "
        "off = no graph, no weak pairs (also when the consistency stage is off or its method is none). The "
        "margin cannot tell a corridor from a look-alike one, the motion between the closures can: aces' verified "
        "edges 77 -> 99 % right, coverage 23 -> 74 % (README)")
    graph_false_accept_rate: float = Field(0.02, gt=0, lt=1, description="graph_check weak or all: share of the "
                                           "null's far half whose margin passes the weak pairs' threshold (the "
                                           "pose graph judges the pairs that pass it); 0.002 (as the null's): "
                                           "aces' coverage 74 % against 91 %; 0.05 with graph_weak = together "
                                           "let a flipped corridor into csail's graph (README)")
    graph_weak: Literal["together", "after"] = Field(
        "after", description="graph_check weak or all: together = one graph judges the weak pairs with the "
        "others; after = the others first (as graph_check says), then the weak ones against every closure kept so "
        "far taken as an inlier, and only where the odometry or those closures tie the pair's frames: weak pairs "
        "can neither outvote the others nor join stretches of odometry (cut by failed links) alone "
        "(freiburg-campus at graph_false_accept_rate 0.02 with together: 38 closures 195 m off kept, README)")
    graph_weak_max_gaps: int = Field(1, ge=0, description="graph_weak after: a weak pair whose frames at most this "
                                     "many failed links separate (in one run) counts as tied by the odometry: the "
                                     "pairs that cross a lone failed link check each other through the motion on "
                                     "either side, stretches cut by many float (README); with link_bridge on "
                                     "(the default) a 2D laser link is cut only where no measured link is beside it")
    prior_translation: float = Field(1.0, gt=0, description="prior_check: metres between the matched and the "
                                     "predicted position")
    prior_rotation_deg: float = Field(10.0, gt=0, description="prior_check: degrees between the matched and the "
                                      "predicted heading")
    prior_false_accept_rate: float = Field(0.02, gt=0, lt=1, description="prior_check: share of the null's pairs "
                                           "whose likelihood passes (a false pair must also land on the predicted "
                                           "pose); 0.1 covered more of csail and fhw but let wrong pairs around "
                                           "look-alike stretches through on freiburg-campus (README)")
    lidar_submap_radius: float = Field(3.0, ge=0, description="metres of travel; 3D LiDAR, threshold_rule = null: "
                                       "the later frame of a pair is registered against the earlier frame's local "
                                       "submap, the frame and its temporal neighbours this close along the chained "
                                       "registrations (calibrate), and the null is scored the same way; a pair "
                                       "that passes is checked the other way too and scores the lower fitness; "
                                       "0 = scan against scan (README: local submaps for 3D LiDAR)")
    lidar_submap_max_frames: int = Field(3, ge=0, description="3D LiDAR submaps: at most this many neighbours "
                                         "each way; pairs this close in time are checked scan against scan")
    lidar_registration_window: int = Field(
        2, ge=1, description="3D LiDAR, threshold_rule = null: calibrate registers each frame with the frames up "
        "to this many ahead, not all temporal.window neighbours; the submap chain and the odometry use the "
        "nearest registration that holds, and eps_i (kept for comparison) is not needed (reverse:2000: 3,997 "
        "instead of 9,985 checks). threshold_rule = tfvpr registers all of them")
    submap_radius: float = Field(10.0, gt=0, description="metres of travel; 2D laser submaps hold the temporal "
                                 "neighbours this close along the chained registrations")
    submap_max_frames: int = Field(12, ge=0, description="2D laser submaps: at most this many neighbours each way")
    search_window: float = Field(2.5, gt=0, description="metres; correlative matcher searches translations "
                                 "within +- this (all headings)")
    link_repair: bool = Field(True, description="2D laser: a consecutive-scan link that fails is registered "
                              "again, each scan against the other's submap of the frames on its side (a sharp turn "
                              "or a doorway leaves two 180-degree scans too little in common); kept when it beats "
                              "every other pose of its search by a clear margin (README: links that hold where the scans do not)")
    link_step_prior: float = Field(1.0, ge=0, description="2D laser: every consecutive-scan link that holds is "
                                   "refined by ICP with a prior toward the sequence's typical step (the median of "
                                   "its confident links), of this weight: a 1 m deviation costs as much as one of "
                                   "256 scan points 1 m off its wall; decides along corridors, where the walls "
                                   "say nothing; 0 = off (README: links that hold where the scans do not)")
    link_submap_refine: bool = Field(True, description="2D laser: last, every consecutive-scan link that holds is "
                                     "refined, in time order, by ICP of the later scan against the submap of the "
                                     "earlier frame and the frames before it (submap_radius, submap_max_frames), "
                                     "built from the links refined so far: a scan-to-map front end, whose links "
                                     "drift less than scan-to-scan ones (README: links refined against submaps)")
    link_bridge: bool = Field(True, description="2D laser: last, every consecutive-scan link still failed is "
                              "bridged at constant velocity (the mean step of the measured links on either side), "
                              "a guess for the odometry at a guess's noise in the pose graph, not for the submaps; "
                              "off, a failed link cuts the odometry and verify's weak pairs across more than "
                              "graph_weak_max_gaps of them are refused (README: bridged links)")
    link_predict_min_fit: float = Field(0.0, ge=0, le=1, description="2D laser: a consecutive-scan link still "
                                        "failed after the repair as ambiguous or too long (a corridor slid along) is "
                                        "predicted from its neighbours after the step prior (their mean step with the "
                                        "matcher's rotation, refined by ICP with a prior toward that step) and kept "
                                        "for the odometry, at a guess's noise in the pose graph, not for the "
                                        "submaps, when its scan lies on the previous scan's lines at least this "
                                        "share as well as at the matched pose (0.85 measured); 0 = off, the "
                                        "default: it won indoors and lost outdoors (README: predicted links)")


class BaselineConfig(Section):
    sc_shortlist: int = Field(25, ge=1, description="scancontext: ring-key neighbours (faiss) re-ranked by "
                              "column-shift distance; farther ranks keep the ring-key order")
    vlad_clusters: int = Field(64, ge=2, description="vlad: vocabulary size (k-means on the sequence's ORB features)")
    vlad_dim: int = Field(256, ge=8, description="vlad: PCA dimension of the descriptor (capped at frames - 1)")
    vlad_train_features: int = Field(32_000, ge=100, description="vlad: features sampled to learn the vocabulary")
    vlad_kmeans_iterations: int = Field(20, ge=1, description="vlad: k-means iterations")


class ConsistencyConfig(Section):
    enabled: bool = Field(True, description="check the verified loop closures against the odometry in a robust "
                          "pose graph (runs with expand enabled); rejected ones get edges.consistent = false")
    method: Literal["gnc", "pcm+gnc", "pcm", "none"] = Field(
        "gnc", description="gnc = GTSAM graduated non-convexity (truncated least squares); pcm+gnc = pairwise "
        "consistency (PCM, largest consistent set) first; pcm = PCM alone; none = keep all, plain least squares")
    odometry: Literal["auto", "dataset", "registrations"] = Field(
        "auto", description="auto = the dataset's own odometry when it has one (CARMEN, odometry.txt, ROS "
        "bags) and it is not the dataset's ground truth (a corrected CARMEN log carries the corrected poses "
        "there), else the chained registrations of consecutive frames (calibrate); also what closure "
        "propagation (expand) predicts with")
    odometry_min_fitness: float = Field(
        0.5, ge=0, le=1, description="odometry = registrations, 3D LiDAR: a registration of nearby frames with "
        "a lower ICP fitness is not used (kitti00:1500: one at 0.32 turned the chain by 171 degrees; every "
        "other consecutive one scored 0.57 or more); frames with none left get a loose step (a gap)")
    odom_sigma_t: float = Field(0.05, gt=0, description="metres; odometry noise per frame step")
    odom_sigma_r: float = Field(0.01, gt=0, description="radians; odometry heading noise per frame step")
    odom_bias_r: float = Field(0.002, ge=0, description="radians per step of systematic heading drift PCM allows")
    closure_sigma_t: float = Field(0.2, gt=0, description="metres; loop-closure translation noise")
    closure_sigma_r: float = Field(0.05, gt=0, description="radians; loop-closure rotation noise")
    probability: float = Field(
        0.95, gt=0, lt=1, description="chi-square inlier bound of GNC and PCM; 0.99 kept 15 wrong closures of "
        "freiburg-campus's 1,322 against 13 (and 5 of fhw's 1,242 against 3), the same closures judged (README)")
    keep_rejected: bool = Field(False, description="also write closures judged inconsistent into "
                                "loop_closures.g2o and the DeepMapping2 arrays")


class ExportConfig(Section):
    group_size: int = Field(8, ge=2, description="G: DeepMapping2 group size (column 0 = the frame)")
    information_scale: float = Field(100.0, gt=0, description="g2o information = scale * verification score")


class EvaluateConfig(Section):
    radius: float = Field(3.0, gt=0, description="metres; R, ground-truth neighbour radius")
    exclude_window: int = Field(30, ge=0, description="W: frames within W of the query are excluded")
    report_examples: int = Field(4, ge=0, description="query frames drawn with their top retrievals")


class PipelineConfig(Section):
    run: RunConfig = RunConfig()
    ingest: IngestConfig = IngestConfig()
    temporal: TemporalConfig = TemporalConfig()
    net: NetConfig = NetConfig()
    train: TrainConfig = TrainConfig()
    expand: ExpandConfig = ExpandConfig()
    verify: VerifyConfig = VerifyConfig()
    baseline: BaselineConfig = BaselineConfig()
    consistency: ConsistencyConfig = ConsistencyConfig()
    export: ExportConfig = ExportConfig()
    evaluate: EvaluateConfig = EvaluateConfig()


# Variants are presets over the same code path (paper names).
VARIANT_PRESETS: dict[str, dict[str, dict[str, object]]] = {
    "sptm": {"train": {"augment": False}, "expand": {"enabled": False}, "temporal": {"source": "temporal"}},
    "sptm+a": {"train": {"augment": True}, "expand": {"enabled": False}, "temporal": {"source": "temporal"}},
    "sptm+f": {"train": {"augment": False}, "expand": {"enabled": True}, "temporal": {"source": "temporal"}},
    "tfvpr": {"train": {"augment": True}, "expand": {"enabled": True}, "temporal": {"source": "temporal"}},
    "supervised": {"train": {"augment": True}, "expand": {"enabled": False}, "temporal": {"source": "ground_truth"}},
    # fixed descriptors; their feature neighbours are still verified and exported like the learned ones
    "scancontext": {"expand": {"enabled": True}, "temporal": {"source": "temporal"}},
    "vlad": {"expand": {"enabled": True}, "temporal": {"source": "temporal"}},
}
