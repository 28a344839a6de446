"""Reliability and safety of real runs: SIGKILL anywhere then resume, damaged cache entries, a full disk,
Ctrl-C, and untrusted files (no unsafe deserialisation in the package, malicious checkpoints refused).

All runs use 40 frames of the session's simulated LiDAR drive with their ground-truth poses (so evaluate
runs and its metrics are compared too) and small settings; one uninterrupted reference run is shared and copied where a test needs to damage it.
The full kill campaign (>= 20 kills over every stage) is bench/kill_resume.py.
"""
from __future__ import annotations

import ast
import contextlib
import errno
import hashlib
import json
import logging
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from bench.kill_resume import (FAST_ARGS, compare_runs, finished_nodes, plan_kills, reference_run, run_campaign,
                               same_value, start_run)
from schemas.errors import PipelineError
from pipeline.runner import MANIFEST, entry_problem

ROOT = Path(__file__).resolve().parents[1]
ARGS = FAST_ARGS + ["--set", "run.workers=1"]  # one process: the cheapest real run
PACKAGE_DIRS = ("pipeline", "stages", "schemas")


@pytest.fixture(scope="module")
def reference(lidar40, tmp_path_factory) -> tuple[Path, dict]:
    """An uninterrupted run (node order and reference seconds per node)."""
    run_dir = tmp_path_factory.mktemp("reliability-ref") / "run"
    return run_dir, reference_run(lidar40, run_dir, ARGS, timeout=600)


def copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)  # real copies: RUN/export hard links must not tie the copy to the reference
    return dst


def entry_of(run_dir: Path, node_id: str) -> Path:
    for manifest in (run_dir / "cache").glob(f"*/*/{MANIFEST}"):
        if json.loads(manifest.read_text())["node"] == node_id:
            return manifest.parent
    raise AssertionError(f"no entry for {node_id} in {run_dir}")


def all_entries_intact(run_dir: Path) -> list[str]:
    """Problems of every entry that claims to be complete (has a manifest)."""
    return [f"{m.parent}: {entry_problem(m.parent)}" for m in (run_dir / "cache").glob(f"*/*/{MANIFEST}")
            if entry_problem(m.parent) is not None]


def config_for(args: list[str]):
    from pipeline.config import resolve_config

    overrides = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
    return resolve_config(overrides=overrides, epochs=int(args[args.index("--epochs") + 1]))


# ------------------------------------------------------------------------------------------------
# 1. kill anywhere, resume exactly


def test_sigkill_inside_stages_then_resume_gives_identical_exports(lidar40, reference, tmp_path):
    ref_dir, info = reference
    kills = plan_kills(info["order"], info["seconds"], 3, seed=11, targets=["calibrate", "train@1", "verify@2"])
    campaign = run_campaign(lidar40, tmp_path, ARGS, ref_dir, info["order"], info["seconds"], kills,
                            timeout=300)
    report = [asdict(k) for k in kills]
    assert "evaluate" in info["order"] and (ref_dir / "report" / "metrics.json").is_file()  # compared below
    assert len(campaign.killed) >= 2, report
    assert [r["differences"] for r in campaign.rounds] == [[] for _ in campaign.rounds], report
    assert campaign.survived == len(campaign.killed)
    # SIGKILL leaves RUN/lock behind; the next attempt saw its pid gone and took it over
    assert any(k.took_over_stale_lock for k in campaign.kills), report


def test_lidar_pair_checks_are_bit_reproducible(reference):
    """The premise of exact resume: a shard checked twice gives the same bits (open3d's multi-threaded
    ICP reductions once made poses differ in the last digits from run to run)."""
    from stages.geometry.paircheck import FrameStore, check_params, check_shard, pairs_array

    store = FrameStore(entry_of(reference[0], "ingest"))
    src = np.repeat(np.arange(36), 3)
    pairs = pairs_array(src, src + np.tile([1, 2, 3], 36))
    task = store.tasks(pairs, len(pairs), check_params(config_for(ARGS).verify.model_dump()))[0]
    first = check_shard(task)
    for _ in range(2):
        again = check_shard(task)
        for name in first.column_names:
            assert all(same_value(a, b) for a, b in zip(first.column(name).to_pylist(),
                                                          again.column(name).to_pylist())), name


# ------------------------------------------------------------------------------------------------
# 2. cache integrity


@contextlib.contextmanager
def captured_log():
    """The lines the run logs (what the CLI prints on stderr), whatever handlers the logger has."""
    logger = logging.getLogger("tfvpr")
    lines: list[str] = []
    handler = logging.Handler(logging.INFO)
    handler.emit = lambda record: lines.append(record.getMessage())
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield lines
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def test_truncated_and_altered_entry_files_are_detected_redone_and_identical(lidar40, reference, tmp_path):
    from pipeline.job import run_job

    ref_dir, _ = reference
    run_dir = copy_run(ref_dir, tmp_path / "run")
    train1, ingest = entry_of(run_dir, "train@1"), entry_of(run_dir, "ingest")
    before = {node: json.loads((entry_of(run_dir, node) / MANIFEST).read_text())["files"]
              for node in ("train@1", "ingest")}
    checkpoint = train1 / "checkpoint.pt"
    os.truncate(checkpoint, checkpoint.stat().st_size // 2)
    net_input = ingest / "net_input.npy"
    data = bytearray(net_input.read_bytes())
    data[-5] ^= 0xFF  # same size, one float altered
    net_input.write_bytes(bytes(data))

    with captured_log() as lines:
        run_job(lidar40, run_dir, config_for(ARGS), quiet=True)  # in-process: no start-up cost
    text = "\n".join(lines)
    warnings = [line for line in lines if "redoing it" in line]
    assert len(warnings) == 2, text  # one line per damaged entry
    assert any(w.startswith("ingest") and "net_input.npy" in w for w in warnings), warnings
    assert any(w.startswith("train@1") and "checkpoint.pt" in w and "truncated" in w for w in warnings), warnings
    ran = [line.split()[0] for line in text.splitlines() if " ran in " in line]
    assert ran == ["ingest", "train@1"], text  # downstream keys did not change: their entries are reused
    for node, files in before.items():  # the redone entries are byte for byte the originals
        assert json.loads((entry_of(run_dir, node) / MANIFEST).read_text())["files"] == files, node
    assert compare_runs(ref_dir, run_dir) == []


# ------------------------------------------------------------------------------------------------
# 3. faults: disk full, Ctrl-C


def test_disk_full_inside_a_stage_is_one_clean_error_and_a_rerun_succeeds(lidar40, reference, tmp_path,
                                                                          monkeypatch):
    from pipeline.job import run_job

    ref_dir, _ = reference
    run_dir = copy_run(ref_dir, tmp_path / "run")
    export_entry = entry_of(run_dir, "export")
    shutil.rmtree(export_entry)  # only export runs again (its key is unchanged)
    entries = sorted(p.name for p in (run_dir / "cache").glob("*/*"))
    real_save = np.save

    def disk_full_in_export(file, *args, **kwargs):
        if "/cache/export/" in str(file):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as a real write() raises it: no file name
        return real_save(file, *args, **kwargs)

    monkeypatch.setattr(np, "save", disk_full_in_export)
    with pytest.raises(PipelineError) as info:
        run_job(lidar40, run_dir, config_for(ARGS), quiet=True)
    message = str(info.value)
    assert info.value.exit_code == 2 and "No space left on device" in message and "\n" not in message
    assert f"cache/export/{export_entry.name}.partial" in message  # names the path being written
    assert not export_entry.exists() and all_entries_intact(run_dir) == []
    # nothing else ran (the in-process config has the CLI's cache keys) and nothing else was touched
    assert sorted(p.name for p in (run_dir / "cache").glob("*/*") if not p.name.endswith(".partial")) == entries
    assert not (run_dir / "lock").exists()

    monkeypatch.undo()
    run_job(lidar40, run_dir, config_for(ARGS), quiet=True)
    assert compare_runs(ref_dir, run_dir) == []


@pytest.fixture
def small_filesystem(tmp_path):
    """A tmpfs mounted for the test (root only): a real disk that fills up."""
    mount = tmp_path / "fs"
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(mount)], capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {made.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _resize(mount: Path, size_bytes: int) -> None:
    subprocess.run(["mount", "-o", f"remount,size={size_bytes}", str(mount)], check=True)


def test_full_filesystem_exits_2_with_one_line_and_resumes(lidar40, reference, small_filesystem):
    from pipeline.job import run_job

    ref_dir, _ = reference
    run_dir = copy_run(ref_dir, small_filesystem / "run")
    train2 = entry_of(run_dir, "train@2")
    checkpoint_size = (train2 / "checkpoint.pt").stat().st_size
    shutil.rmtree(train2)
    used = shutil.disk_usage(small_filesystem).used
    _resize(small_filesystem, used + checkpoint_size // 2)  # train@2's checkpoint cannot fit

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(lidar40), "--out", str(run_dir), *ARGS, "--quiet"]
    full = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    lines = full.stderr.strip().splitlines()
    assert full.returncode == 2, full.stderr
    assert "Traceback" not in full.stderr and [line.startswith("error:") for line in lines].count(True) == 1
    assert "No space left on device" in lines[-1] and f"{train2.name}.partial/checkpoint.pt" in lines[-1]
    assert all_entries_intact(run_dir) == [] and not train2.exists()
    assert not list(train2.parent.glob(f"{train2.name}.partial/.checkpoint.pt.*")), "temp file left behind"

    _resize(small_filesystem, used + 64 * checkpoint_size)
    run_job(lidar40, run_dir, config_for(ARGS), quiet=True)  # the same run, in-process (no start-up)
    assert compare_runs(ref_dir, run_dir) == []


def test_ctrl_c_exits_130_with_one_line_and_resumes_cleanly(lidar40, reference, tmp_path):
    from pipeline.job import run_job

    ref_dir, _ = reference
    run_dir = copy_run(ref_dir, tmp_path / "run")
    for node in ("calibrate", "train@1"):  # a few seconds of work to interrupt
        shutil.rmtree(entry_of(run_dir, node))
    log = tmp_path / "interrupted.stderr"
    proc = start_run(lidar40, run_dir, ARGS, log)
    deadline = time.monotonic() + 120
    while "temporal" not in finished_nodes(log.read_text()) and proc.poll() is None:
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.01)
    time.sleep(0.3)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole foreground group
    assert proc.wait(60) == 130, log.read_text()
    text = log.read_text()
    lines = text.strip().splitlines()
    assert "Traceback" not in text, text
    assert lines[-1].startswith("interrupted:") and sum(line.startswith("interrupted:") for line in lines) == 1
    assert not (run_dir / "lock").exists()  # released, not left stale
    assert all_entries_intact(run_dir) == []

    run_job(lidar40, run_dir, config_for(ARGS), quiet=True)  # the same run, in-process (no start-up)
    assert compare_runs(ref_dir, run_dir) == []


def test_ctrl_c_while_a_module_initialises_is_delivered_after_it(tmp_path):
    """open3d interrupted mid-initialisation makes the process exit 1 with leak reports; the run imports it
    with SIGINT held back, and the interrupt then arrives as a plain KeyboardInterrupt."""
    (tmp_path / "slow_init.py").write_text(
        "import os, signal, time\nos.kill(os.getpid(), signal.SIGINT)\ntime.sleep(0.2)\nCOMPLETE = True\n")
    script = ("import sys\nfrom pipeline.job import import_deferring_ctrl_c\n"
              "try:\n    import_deferring_ctrl_c('slow_init')\n    print('no interrupt')\n"
              "except KeyboardInterrupt:\n    print('complete' if sys.modules['slow_init'].COMPLETE else 'partial')\n")
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{tmp_path}")
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "complete", done.stderr


# ------------------------------------------------------------------------------------------------
# 5. untrusted files


def unsafe_calls(source: str, name: str = "<source>") -> list[str]:
    """Deserialisation that can run code, and shells: what a crafted file or string could turn into code."""
    found = []
    for node in ast.walk(ast.parse(source, name)):
        where = f"{name}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            modules = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            for module in modules:
                if module.split(".")[0] in ("pickle", "cPickle", "dill", "shelve", "marshal", "cloudpickle"):
                    found.append(f"{where}: imports {module}")
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        attr = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
        owner = func.value.id if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) else ""
        keywords = {k.arg: k.value for k in node.keywords}

        def true(key):
            value = keywords.get(key)
            return value is not None and not (isinstance(value, ast.Constant) and not value.value)

        if owner == "torch" and attr == "load":
            value = keywords.get("weights_only")
            if not (isinstance(value, ast.Constant) and value.value is True):
                found.append(f"{where}: torch.load without weights_only=True")
        if owner in ("np", "numpy") and attr == "load" and true("allow_pickle"):
            found.append(f"{where}: np.load(allow_pickle=...)")
        if true("shell"):
            found.append(f"{where}: shell=True")
        if owner == "os" and attr in ("system", "popen") or owner == "" and attr in ("eval", "exec"):
            found.append(f"{where}: {owner + '.' if owner else ''}{attr}()")
        if owner in ("pd", "pandas") and attr == "read_pickle" or owner == "yaml" and attr in ("load", "unsafe_load"):
            found.append(f"{where}: {owner}.{attr}()")
    return found


def test_the_checker_finds_each_unsafe_pattern():
    bad = ("import pickle\nfrom dill import loads\ntorch.load(p)\ntorch.load(p, weights_only=False)\n"
           "np.load(p, allow_pickle=True)\nsubprocess.run(c, shell=True)\nos.system(c)\neval(s)\n")
    assert len(unsafe_calls(bad)) == 8
    assert unsafe_calls("torch.load(p, map_location='cpu', weights_only=True)\nnp.load(p, mmap_mode='r')\n"
                        "np.load(p, allow_pickle=False)\nsubprocess.run(['ls'])\n") == []


def test_package_source_has_no_unsafe_deserialisation_or_shell():
    files = [p for d in PACKAGE_DIRS for p in sorted((ROOT / d).rglob("*.py"))]
    assert len(files) > 20
    found = [hit for p in files for hit in unsafe_calls(p.read_text(), str(p.relative_to(ROOT)))]
    assert found == []


class _Payload:
    """Unpickling this runs code: it writes a marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('code ran')",))


def _set_manifest_entry(entry: Path, rel: str) -> None:
    """What an attacker with write access would do: make the cache manifest agree with the new file."""
    manifest = json.loads((entry / MANIFEST).read_text())
    data = (entry / rel).read_bytes()
    manifest["files"][rel] = {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (entry / MANIFEST).write_text(json.dumps(manifest))


def test_malicious_checkpoints_are_refused_not_executed(lidar40, reference, tmp_path):
    import torch

    from pipeline.job import run_job
    from stages.learning.embedding import embed_dataset
    from stages.learning.nets import build_network
    from stages.learning.training import load_checkpoint, make_optimizer

    marker = tmp_path / "pwned"
    probe = tmp_path / "probe"
    pickle.loads(pickle.dumps(_Payload(probe)))
    assert probe.exists()  # the payload really runs when unpickled

    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps({"model": _Payload(marker), "optimizer": {}, "meta": {}}))
    zipped = tmp_path / "zipped.pt"
    torch.save({"model": _Payload(marker), "optimizer": {}, "meta": {}}, zipped)
    model = build_network("lidar", (8, 16), 2, 8, input_shape=(32, 3))
    for path in (raw, zipped):
        with pytest.raises(PipelineError, match=path.name):
            load_checkpoint(path, model, make_optimizer(model))
    assert not marker.exists()

    # a run whose train@1 checkpoint (and manifest) was replaced: train@2 loads it and stops
    run_dir = copy_run(reference[0], tmp_path / "run")
    train1 = entry_of(run_dir, "train@1")
    shutil.copyfile(zipped, train1 / "checkpoint.pt")
    _set_manifest_entry(train1, "checkpoint.pt")
    shutil.rmtree(entry_of(run_dir, "train@2"))
    with pytest.raises(PipelineError, match="checkpoint.pt"):
        run_job(lidar40, run_dir, config_for(ARGS), quiet=True)
    assert not marker.exists()

    # a shared RUN/model whose weights were swapped (a new file: the cache entry behind it is untouched)
    weights = run_dir / "model" / "weights.pt"
    weights.unlink()
    shutil.copyfile(zipped, weights)
    with pytest.raises(PipelineError, match="weights.pt"):
        embed_dataset(run_dir / "model", lidar40, tmp_path / "d.npy")
    assert not marker.exists() and not (tmp_path / "d.npy").exists()
