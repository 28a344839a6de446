"""The stage graph of one run: which nodes exist, their config slices and upstream artifacts.

ingest -> temporal -> [calibrate] -> per epoch: train -> (expand -> verify -> merge) -> [consistency] -> export
-> [evaluate] -> report (every run; evaluate only with ground-truth poses)

A training-free baseline (scancontext, vlad) has one describe node in place of the epochs: its descriptors
do not change with the labels, so one expand -> verify -> merge pass is all there is to do.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.codehash import code_digest
from pipeline.config import config_slice
from schemas.errors import ConfigError, DatasetError
from pipeline.runner import Node
from schemas.config import BASELINE_KEY_PREFIX, TRAINING_FREE, PipelineConfig
from stages import (calibrate, consistency, describe, evaluate, expand, export, ingest, merge, report, temporal, train,
                    verify)


# keys that change how work is split, never its result: kept out of cache keys
PARALLELISM_KEYS = ("ingest.chunk_frames", "verify.shard_pairs", "expand.chunk_frames")
# consistency settings the propagation's seed check (expand.propagation_seeds = consistent) and verify.graph_check use
SEED_CHECK_KEYS = {"method", "probability", "odom_sigma_t", "odom_sigma_r", "odom_bias_r", "closure_sigma_t",
                   "closure_sigma_r"}


def _node(module, conf: PipelineConfig, deps: dict[str, str] | None = None, epoch: int | None = None,
          extra: dict | None = None, **kw) -> Node:
    sliced = config_slice(conf, *module.SECTIONS)
    sliced.update(extra or {})
    unhashed = tuple(k for k in PARALLELISM_KEYS if k.split(".")[0] in sliced)
    return Node(stage=module.__name__.rsplit(".", 1)[-1], main=module.main, version=module.VERSION,
                conf=sliced, deps=deps or {}, epoch=epoch, unhashed=unhashed, code=code_digest(module.__name__), **kw)


def check_config(conf: PipelineConfig, n_frames: int, has_poses: bool, dataset_root: Path, modality: str) -> None:
    """Refuse settings that cannot work on this dataset before anything runs."""
    needs = TRAINING_FREE.get(conf.run.variant)
    if needs is not None and needs != modality:
        raise ConfigError(f"variant '{conf.run.variant}' works on {needs} data and this dataset is {modality} "
                          f"(use {'vlad' if needs == 'lidar' else 'scancontext'} instead)", where=dataset_root)
    if conf.temporal.source == "ground_truth" and not has_poses:
        raise ConfigError(f"variant '{conf.run.variant}' needs ground-truth poses (poses.txt) and this "
                          "dataset has none", where=dataset_root)
    if conf.train.queries_per_batch > n_frames:
        raise ConfigError(f"train.queries_per_batch = {conf.train.queries_per_batch} is larger than the "
                          f"dataset ({n_frames} frames)", where="train.queries_per_batch")
    temporal.check_length(n_frames, conf.temporal.window, conf.temporal.negative_factor, dataset_root)


def _baseline_slice(conf: PipelineConfig, variant: str | None = None) -> dict:
    """Only the chosen baseline's own keys (and the seed for vlad's sampling) enter its cache key."""
    variant = variant or conf.run.variant
    prefix = BASELINE_KEY_PREFIX[variant]
    own = {k: v for k, v in conf.baseline.model_dump().items() if k.startswith(prefix)}
    extra = {"variant": variant, "baseline": own}
    if variant == "vlad":
        extra["seed"] = conf.run.seed
    return extra


def _training_free_for(modality: str) -> str:
    """The modality's training-free baseline (scancontext for LiDAR / 2D laser, vlad for panoramas)."""
    return next(v for v, m in TRAINING_FREE.items() if m == modality)


def build_plan(conf: PipelineConfig, input_manifest: list, modality: str, has_poses: bool) -> list[Node]:
    nodes = [_node(ingest, conf, extra={"modality": modality}, external=input_manifest,
                   publish={"report": "ingest"}),
             _node(temporal, conf, {"frames": "ingest"})]
    labels, model = "temporal", None
    if conf.expand.enabled:
        nodes.append(_node(calibrate, conf, {"frames": "ingest", "labels": "temporal"}, resumable=True))
    training_free = conf.run.variant in TRAINING_FREE
    # a second space of candidates: the training-free descriptor, computed once (describe), no epoch changes it
    second = conf.expand.enabled and not training_free and "training_free" in conf.expand.sources
    if second:
        nodes.append(_node(describe, conf, {"frames": "ingest"},
                           extra=_baseline_slice(conf, _training_free_for(modality))))
    propagated = conf.expand.enabled and not training_free and "propagated" in conf.expand.sources and \
        modality != "panorama"  # panorama odometry has no metric scale to pair frames by
    epochs = []
    for e in range(1, (1 if training_free else conf.run.epochs) + 1):
        if training_free:
            nodes.append(_node(describe, conf, {"frames": "ingest"}, extra=_baseline_slice(conf)))
        else:
            deps = {"frames": "ingest", "labels": labels}
            if model:
                deps["model"] = model
            nodes.append(_node(train, conf, deps, epoch=e, extra={"seed": conf.run.seed}))
        model = nodes[-1].id
        epochs.append(model)
        if conf.expand.enabled:
            deps = {"model": model, "labels": labels, **({"free": "describe"} if second else {})}
            extra = {"space": "training_free" if training_free else "learned"}
            if propagated and e > 1:  # the closures of earlier epochs, paired around by the odometry
                deps.update(frames="ingest", calibration="calibrate")
                extra["odometry"] = {"choice": conf.consistency.odometry,
                                     "min_fitness": conf.consistency.odometry_min_fitness}
                if conf.expand.propagation_seeds == "consistent":  # the seeds checked as the consistency stage does
                    extra["seed_check"] = conf.consistency.model_dump(include=SEED_CHECK_KEYS)
            nodes.append(_node(expand, conf, deps, epoch=e, extra=extra))
            graph = {}  # verify.graph_check: 2D pairs checked as the consistency stage does
            if conf.verify.graph_check != "off" and conf.consistency.enabled and conf.consistency.method != "none" \
                    and modality != "panorama":  # method none keeps every closure: no check at all
                graph = {"closure_check": {**conf.consistency.model_dump(include=SEED_CHECK_KEYS),
                                           "odometry": conf.consistency.odometry,
                                           "min_fitness": conf.consistency.odometry_min_fitness}}
            nodes.append(_node(verify, conf, {"candidates": nodes[-1].id, "frames": "ingest", "labels": labels,
                                              "calibration": "calibrate"}, epoch=e, extra=graph, resumable=True))
            nodes.append(_node(merge, conf, {"labels": labels, "verified": nodes[-1].id}, epoch=e))
            labels = nodes[-1].id
    export_deps = {"frames": "ingest", "model": model, "labels": labels}
    if conf.expand.enabled and conf.consistency.enabled:  # verified closures against the odometry
        nodes.append(_node(consistency, conf, {"frames": "ingest", "calibration": "calibrate", "labels": labels}))
        export_deps["consistency"] = nodes[-1].id
    nodes.append(_node(export, conf, export_deps, publish={"export": "export", "model": "model"}))
    if has_poses:
        deps = {"frames": "ingest", "export": "export", **{f"epoch{i + 1}": m for i, m in enumerate(epochs)}}
        nodes.append(_node(evaluate, conf, deps, extra={"variant": conf.run.variant}))
    # every run gets a report; it reads each node's manifest (seconds, summary), so it depends on all of them
    deps = {"frames": "ingest", "export": "export", "labels": labels,
            **{role: dep for role, dep in (("calibration", "calibrate"), ("consistency", "consistency"),
                                           ("evaluate", "evaluate")) if any(nd.id == dep for nd in nodes)},
            **{f"{report.STAGE_ROLE}{nd.id}": nd.id for nd in nodes}}
    nodes.append(_node(report, conf, deps, extra={"variant": conf.run.variant}, publish={"": "report"}))
    return nodes


@dataclass
class StageEnv:
    """What a stage gets besides its config slice and inputs: shared services of the run."""
    dataset: Any
    seed: int
    variant: str
    device: str
    progress: Any
    executor_factory: Any
    epoch: int | None = None
    version: str = ""  # the tool's version, stamped into exports
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("tfvpr"))
    started: float = field(default_factory=time.perf_counter)

    @property
    def dataset_root(self) -> Path:
        return self.dataset.root

    @property
    def executor(self):
        return self.executor_factory()

    def elapsed(self) -> float:
        return time.perf_counter() - self.started


def dataset_summary(spec) -> tuple[int, bool]:
    if not spec.frames:
        raise DatasetError("the dataset has no frames", where=spec.root)
    return len(spec.frames), spec.poses is not None
