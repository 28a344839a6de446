"""The `tfvpr-pipeline` command line (typer). Heavy libraries load inside the commands that need them."""
from __future__ import annotations

import contextlib
import functools
import logging
import os
import sys
from pathlib import Path
from typing import List, Optional

import typer

from pipeline import __version__
from schemas.errors import PipelineError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="TF-VPR auto-labelling: a raw LiDAR / panorama sequence in, a place-recognition graph out.")
log = logging.getLogger("tfvpr")


def _setup_logging(quiet: bool) -> None:
    logger = logging.getLogger("tfvpr")
    if not any(getattr(h, "_tfvpr_console", False) for h in logger.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler._tfvpr_console = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
    logger.setLevel(logging.WARNING if quiet else logging.INFO)
    logger.propagate = False


def _ignore_further_ctrl_c() -> None:
    """The run has stopped and kept what it finished; another Ctrl-C now (while workers stop, or while the
    interpreter shuts down, when Python has put SIGINT back to its default action) would end the process
    as killed by SIGINT instead of with 130."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _exit_interrupted() -> None:
    """End an interrupted run with status 130 now. The run has unwound (lock released, finished entries
    kept) and said so; what is left is interpreter shutdown, which still ended the process as killed by
    SIGINT (-2 to the parent) in about one Ctrl-C test in five, even with SIGINT ignored by then (cause
    not pinned down; not seen under strace). Skipping the shutdown skips atexit hooks: the stages' pools
    and clusters are closed by the run itself before this point."""
    _ignore_further_ctrl_c()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(130)


def friendly(fn):
    """Bad input ends in one line on stderr and exit 2 (3 for a held lock); no traceback."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except PipelineError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(exc.exit_code)
        except KeyboardInterrupt:
            _ignore_further_ctrl_c()
            typer.echo("interrupted: finished stages and shards are kept; rerun the same command to resume",
                       err=True)
            raise typer.Exit(130)
        except MemoryError:
            typer.echo("error: out of memory", err=True)
            raise typer.Exit(2)
        except Exception as exc:  # a bug, not bad input: one line, traceback on request
            if os.environ.get("TFVPR_DEBUG"):
                raise
            typer.echo(f"internal error: {type(exc).__name__}: {exc} (set TFVPR_DEBUG=1 for the traceback)",
                       err=True)
            raise typer.Exit(1)
    return wrapper


def _version(value: bool) -> None:
    if value:
        typer.echo(f"tfvpr-pipeline {__version__}")
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="print the version and exit")) -> None:
    pass


@app.command()
@friendly
def run(dataset: Path = typer.Argument(..., help="dataset folder (generic, KITTI odometry or CARMEN logs) or a "
                                                 "ROS bag (.bag, ROS 2 bag folder, .mcap)"),
        out: Optional[Path] = typer.Option(None, "--out", help="run directory (default: runs/<dataset name>)"),
        config: Optional[Path] = typer.Option(None, "--config", help="a pipeline.toml with your settings"),
        set_: List[str] = typer.Option([], "--set", help="override one key: section.key=value (repeatable)"),
        variant: Optional[str] = typer.Option(None, "--variant", help="tfvpr | sptm | sptm+a | sptm+f | supervised"),
        epochs: Optional[int] = typer.Option(None, "--epochs", help="training epochs"),
        seed: Optional[int] = typer.Option(None, "--seed", help="random seed"),
        executor: Optional[str] = typer.Option(None, "--executor", help="local | dask"),
        scheduler: Optional[str] = typer.Option(None, "--scheduler", help="dask scheduler address tcp://host:port"),
        force: List[str] = typer.Option([], "--force", help="rerun this stage and everything after it"),
        topic: Optional[str] = typer.Option(None, "--topic", help="ROS bag: the sensor topic (= --set ingest.topic=)"),
        odom_topic: Optional[str] = typer.Option(None, "--odom-topic",
                                                 help="ROS bag: the nav_msgs/Odometry topic (= --set ingest.odom_topic=)"),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bars, warnings only")) -> None:
    """Run the whole pipeline on DATASET (resumes from the run directory's cache)."""
    from pipeline.config import resolve_config
    from pipeline.job import run_job

    _setup_logging(quiet)
    set_ = list(set_) + [f"ingest.{key}={value}" for key, value in (("topic", topic), ("odom_topic", odom_topic))
                         if value is not None]
    conf = resolve_config(config, variant, set_, epochs, seed, executor, scheduler)
    run_dir = out or Path("runs") / dataset.resolve().name
    run_job(dataset, run_dir, conf, set(force), quiet, argv=sys.argv)
    _print_outputs(run_dir)


def _print_outputs(run_dir: Path) -> None:
    typer.echo(f"graph:  {run_dir / 'export' / 'graph.graphml'}  (edges: {run_dir / 'export' / 'edges.parquet'})")
    if (run_dir / "report" / "report.html").is_file():
        typer.echo(f"report: {run_dir / 'report' / 'report.html'}")


@app.command()
@friendly
def simulate(out: Path = typer.Argument(..., help="folder to create (must be empty or absent)"),
             modality: str = typer.Option("lidar", "--modality", help="lidar | panorama"),
             frames: int = typer.Option(300, "--frames", help="number of frames"),
             seed: int = typer.Option(0, "--seed", help="world and trajectory seed"),
             quiet: bool = typer.Option(False, "--quiet", "-q")) -> None:
    """Simulate a dataset (procedural town, trajectory with revisits from other headings, GT poses)."""
    from schemas.errors import ConfigError
    from pipeline.progress import make_progress
    from stages.sim.dataset import simulate_dataset

    if modality not in ("lidar", "panorama"):
        raise ConfigError(f"unknown modality '{modality}' (lidar | panorama)", where="--modality")
    if frames < 1:
        raise ConfigError("--frames must be at least 1", where="--frames")
    simulate_dataset(out, modality, frames, seed, progress=make_progress(quiet))
    typer.echo(f"simulated {frames} {modality} frames into {out}")


@app.command()
@friendly
def inspect(log_path: Path = typer.Argument(..., metavar="LOG", help="a ROS .bag, a ROS 2 bag folder or a .mcap")) -> None:
    """List a ROS bag's topics: type, messages, rate and what each would give the pipeline."""
    from schemas.errors import DatasetError
    from stages.io.bagstream import inspect_log, is_bag_path

    if not is_bag_path(log_path):
        raise DatasetError("not a ROS bag (.bag, .mcap, .db3 or a folder with metadata.yaml)", where=log_path)
    topics = inspect_log(log_path)
    width = max([len(t.topic) for t in topics] + [5])
    typer.echo(f"{'topic':<{width}}  {'type':<30} {'messages':>9} {'rate Hz':>8}  gives")
    for t in topics:
        rate = f"{t.rate_hz:.2f}" if t.rate_hz is not None else "-"
        gives = {"lidar": "lidar frames", "panorama": "panorama frames", "odometry": "odometry"}.get(t.role, "-")
        typer.echo(f"{t.topic:<{width}}  {t.msgtype:<30} {t.count:>9} {rate:>8}  {gives}")


@app.command()
@friendly
def status(run_dir: Path = typer.Argument(..., help="a run directory")) -> None:
    """List the stages of a run as done / stale / missing."""
    from pipeline.job import run_status

    for node_id, state, key in run_status(run_dir):
        typer.echo(f"{node_id:<12} {state:<8} {key[:10]}")


@app.command()
@friendly
def demo(out: Path = typer.Option(Path("runs/demo"), "--out", help="run directory"),
         modality: str = typer.Option("lidar", "--modality", help="lidar | panorama"),
         frames: int = typer.Option(300, "--frames", help="simulated frames"),
         quiet: bool = typer.Option(False, "--quiet", "-q")) -> None:
    """Simulate the small default dataset and run the whole pipeline on it."""
    from pipeline.config import resolve_config
    from pipeline.job import run_job
    from pipeline.progress import make_progress
    from stages.sim.dataset import simulate_dataset

    _setup_logging(quiet)
    data = out.parent / f"{out.name}-data-{modality}-{frames}"
    if not (data / "poses.txt").is_file():
        log.info("simulating %d %s frames into %s", frames, modality, data)
        simulate_dataset(data, modality, frames, 0, progress=make_progress(quiet))
    run_job(data, out, resolve_config(), set(), quiet, argv=sys.argv)
    _print_outputs(out)


@app.command()
@friendly
def embed(model: Path = typer.Argument(..., help="a RUN/model folder"),
          dataset: Path = typer.Argument(..., help="a dataset to embed with it"),
          out: Path = typer.Option(..., "--out", help="descriptors .npy to write (float32 N x D)"),
          topic: str = typer.Option("", "--topic", help="ROS bag: the sensor topic (empty: its only one)")) -> None:
    """Embed a new sequence with a trained model (generalisation, or querying one run against another)."""
    from stages.learning.embedding import embed_dataset

    n, dim = embed_dataset(model, dataset, out, topic=topic)
    typer.echo(f"wrote {n} x {dim} descriptors to {out}")


@app.command("export")
@friendly
def export_cmd(run_dir: Path = typer.Argument(..., help="a finished run directory"),
               format: str = typer.Option(..., "--format", help="parquet | graphml | g2o | deepmapping2")) -> None:
    """(Re)write one export format of a finished run."""
    from schemas.errors import ConfigError
    from stages.export import FORMATS, rewrite

    if format not in FORMATS:
        raise ConfigError(f"unknown format '{format}' ({' | '.join(FORMATS)})", where="--format")
    for path in rewrite(run_dir, format, __version__):
        typer.echo(f"wrote {path}")


@app.command()
@friendly
def compare(runs: List[Path] = typer.Argument(..., help="run directories to compare"),
            out: Optional[Path] = typer.Option(None, "--out", help="also write the tables as Markdown here")) -> None:
    """Final metrics of several runs side by side, plus the paper's ablation layout (SPTM, +A, +F, +A+F)."""
    from pipeline.compare import print_tables, read_runs, render_markdown
    from stages.io.atomic import atomic_write

    summaries = read_runs(runs)
    print_tables(summaries)
    if out is not None:
        text = render_markdown(summaries)
        atomic_write(out, lambda tmp: tmp.write_text(text, encoding="utf-8"))
        typer.echo(f"wrote {out}")


@app.command("config")
def config_cmd() -> None:
    """Print the default configuration (the content of pipeline.toml)."""
    from pipeline.config import render_toml

    typer.echo(render_toml(), nl=False)


def entry() -> None:
    import signal

    # A shell starting us in the background without job control leaves SIGINT ignored; an interrupt sent
    # to the process must still stop the run cleanly between items.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        app()
    except SystemExit as exc:
        if exc.code == 130:
            _exit_interrupted()
        raise
    except KeyboardInterrupt:  # a second interrupt during the first one's clean-up
        _exit_interrupted()


if __name__ == "__main__":
    entry()
