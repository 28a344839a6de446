"""One pipeline run, as a list of named steps: open the dataset, resolve the plan, lock, run, publish."""
from __future__ import annotations

import json
import logging
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

from pipeline import __version__
from pipeline.config import render_toml
from schemas.errors import PipelineError
from pipeline.executors import make_executor
from pipeline.plan import StageEnv, build_plan, check_config, dataset_summary
from pipeline.progress import make_progress
from pipeline.runner import Node, Runner, RunLock, write_json_atomic
from schemas.config import PipelineConfig

log = logging.getLogger("tfvpr")

VERSIONED = ("numpy", "torch", "open3d", "faiss-cpu", "pyarrow", "opencv-python-headless", "networkx", "dask",
             "distributed")


def versions() -> dict[str, str]:
    found = {"tfvpr-pipeline": __version__, "python": platform.python_version()}
    for name in VERSIONED:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "absent"
    return found


def resolve_device(choice: str) -> str:
    import torch

    if choice == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda" and not torch.cuda.is_available():
        from schemas.errors import ConfigError

        raise ConfigError("run.device = cuda but torch sees no GPU", where="run.device")
    return choice


def open_plan(dataset_dir: Path, conf: PipelineConfig):
    """(dataset spec, planned nodes) for a dataset and a resolved config."""
    from stages.io.dataset import input_manifest, open_dataset
    from stages.io.spacing import thin_dataset

    # absolute: dask workers elsewhere read frames by path
    spec = open_dataset(Path(dataset_dir).resolve(), conf.ingest.topic, conf.ingest.odom_topic)
    spec, thinned = thin_dataset(spec, conf.ingest.min_spacing, conf.ingest.min_interval, conf.ingest.min_turn)
    if thinned:
        log.info("%s: %d of %d frames kept (ingest.min_spacing = %g m, ingest.min_turn = %g degrees, "
                 "ingest.min_interval = %g s)", spec.root, len(spec.frames), len(spec.frames) + thinned,
                 conf.ingest.min_spacing, conf.ingest.min_turn, conf.ingest.min_interval)
    n_frames, has_poses = dataset_summary(spec)
    check_config(conf, n_frames, has_poses, spec.root, spec.modality)
    return spec, build_plan(conf, input_manifest(spec), spec.modality, has_poses)


class _Executors:
    """Starts the configured executor on first use (a dask cluster only when a stage needs one)."""

    def __init__(self, conf: PipelineConfig):
        self.conf = conf
        self.executor = None

    def __call__(self):
        if self.executor is None:
            run = self.conf.run
            self.executor = make_executor(run.executor, run.workers, run.scheduler)
            log.info("executor: %s (%s)", run.executor, run.scheduler or f"{run.workers} local workers")
        return self.executor

    def close(self) -> None:
        if self.executor is not None:
            self.executor.close()


def attach_log_file(run_dir: Path) -> logging.Handler:
    handler = logging.FileHandler(run_dir / "log.txt", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logging.getLogger("tfvpr").addHandler(handler)
    return handler


def import_deferring_ctrl_c(module: str) -> None:
    """Import a module with Ctrl-C held back until it is done (main thread only).

    Ctrl-C while open3d initialises leaves it half-built: at exit it prints memory-leak reports and the
    process ends with status 1 instead of 130. Imported here once, later (lazy) imports are no-ops; a
    Ctrl-C during it is raised right after, as a normal KeyboardInterrupt. (Masking SIGINT would not do:
    the signal then goes to another thread, BLAS or torch, and Python still raises it in the import.)"""
    import importlib
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        importlib.import_module(module)
        return
    pending: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: pending.append(signum))
    try:
        importlib.import_module(module)
    finally:
        signal.signal(signal.SIGINT, previous)
    if pending:
        raise KeyboardInterrupt


def run_job(dataset_dir: Path, run_dir: Path, conf: PipelineConfig, force: set[str] | None = None,
            quiet: bool = False, argv: list[str] | None = None) -> dict[str, Path]:
    try:
        return _run_job(dataset_dir, run_dir, conf, force, quiet, argv)
    except ImportError as exc:
        # Ctrl-C while a C extension initialises (open3d, faiss ... imported lazily by a stage) surfaces as
        # ImportError("initialization failed") caused by the KeyboardInterrupt: report it as the interrupt
        if isinstance(exc.__cause__, KeyboardInterrupt) or isinstance(exc.__context__, KeyboardInterrupt):
            raise KeyboardInterrupt from None
        raise


class _Runtime:
    """torch (and open3d for LiDAR) are loaded when the first stage really runs, not before: a rerun that
    reuses every entry skips the ~2.5 s these imports take (most of its time)."""

    def __init__(self, conf: PipelineConfig, modality: str):
        self.conf, self.modality, self.device = conf, modality, None

    def resolve(self) -> str:
        if self.device is None:
            # Ctrl-C during torch's import ends the process in a C++ terminate (pybind11 error_already_set,
            # status -6 instead of 130: seen in tests/test_reliability's Ctrl-C test), as during open3d's
            import_deferring_ctrl_c("torch")
            import torch

            if self.modality == "lidar":  # after torch, as before any stage imports it
                import_deferring_ctrl_c("open3d")
            torch.set_num_threads(self.conf.run.torch_threads)
            self.device = resolve_device(self.conf.run.device)
        return self.device


def _run_job(dataset_dir: Path, run_dir: Path, conf: PipelineConfig, force: set[str] | None,
             quiet: bool, argv: list[str] | None) -> dict[str, Path]:
    spec, nodes = open_plan(dataset_dir, conf)
    runtime = _Runtime(conf, spec.modality)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PipelineError(f"cannot create the run directory: {exc.strerror or exc}", where=run_dir) from None
    with RunLock(run_dir):
        try:  # a full disk or a read-only folder is the user's to fix: one line, not a traceback
            handler = attach_log_file(run_dir)
        except OSError as exc:
            raise PipelineError(f"cannot write the run log: {exc.strerror or exc}", where=run_dir / "log.txt") from None
        # "device" is the requested one until a stage runs and resolves it (a rerun that reuses all has none)
        record = {"dataset": str(Path(dataset_dir).resolve()), "modality": spec.modality, "layout": spec.layout,
                  "frames": len(spec.frames), "command": argv or sys.argv, "seed": conf.run.seed,
                  "variant": conf.run.variant, "config": conf.model_dump(mode="json"), "versions": versions(),
                  "device": conf.run.device, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        try:
            write_json_atomic(run_dir / "run.json", record)
            (run_dir / "config.toml").write_text(render_toml(conf))
        except OSError as exc:
            logging.getLogger("tfvpr").removeHandler(handler)
            handler.close()
            raise PipelineError(f"cannot write the run record: {exc.strerror or exc}",
                                where=exc.filename or run_dir) from None
        log.info("dataset %s: %d %s frames (%s layout%s)", spec.root, len(spec.frames), spec.modality, spec.layout,
                 ", with poses" if spec.poses is not None else "")
        executors = _Executors(conf)
        progress = make_progress(quiet)

        def make_env(node: Node) -> StageEnv:
            device = runtime.resolve()
            if record["device"] != device:
                write_json_atomic(run_dir / "run.json", {**record, "device": device})
                record["device"] = device
            return StageEnv(dataset=spec, seed=conf.run.seed, variant=conf.run.variant, device=device,
                            progress=progress, executor_factory=executors, epoch=node.epoch,
                            version=__version__)

        try:
            done = Runner(run_dir, nodes, make_env).run(force)
            _record_sensor_settings(run_dir, record, done)
            if spec.poses is None:  # said after the run, so an error stays the only line
                log.warning("evaluate skipped: the dataset has no ground-truth poses (report/report.html shows the run "
                            "without metrics)")
            return done
        finally:
            executors.close()
            logging.getLogger("tfvpr").removeHandler(handler)
            handler.close()


def _record_sensor_settings(run_dir: Path, record: dict, done: dict[str, Path]) -> None:
    """run.json also gets what ingest measured of the scans and the settings it derived from them (2D laser:
    verification voxel, normal radius, minimum points, correlative grid), so a run says what it chose."""
    meta_path = done["ingest"] / "meta.json" if "ingest" in done else None
    if meta_path is None or not meta_path.is_file():
        return
    sensor = json.loads(meta_path.read_text()).get("sensor_settings")
    if sensor is not None and record.get("sensor_settings") != sensor:
        record["sensor_settings"] = sensor
        write_json_atomic(run_dir / "run.json", record)


def run_status(run_dir: Path) -> list[tuple[str, str, str]]:
    from schemas.errors import PipelineError

    info_path = run_dir / "run.json"
    if not info_path.is_file():
        raise PipelineError("not a run directory (no run.json)", where=run_dir)
    info = json.loads(info_path.read_text())
    conf = PipelineConfig.model_validate(info["config"])
    _, nodes = open_plan(Path(info["dataset"]), conf)
    return Runner(run_dir, nodes, lambda node: None).status()
