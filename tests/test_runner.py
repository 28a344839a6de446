"""Runner: cache keys, reuse, redo of incomplete or damaged entries, --force, the lock."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys

import pytest

from schemas.errors import EXIT_LOCKED, PipelineError
from pipeline.runner import Node, Runner, RunLock, compute_keys, downstream_of, entry_problem

CALLS: list[str] = []


def _write(name):
    def main(conf, inputs, out, env):
        CALLS.append(name)
        text = json.dumps({"conf": conf, "inputs": sorted(inputs)})
        (out / f"{name}.txt").write_text(text)
        return {"ok": True}
    return main


def make_nodes(a_value=1, b_value=2, external=("x", 1, 2)):
    return [Node("a", _write("a"), 1, {"v": a_value}, external=list(external)),
            Node("b", _write("b"), 1, {"v": b_value}, {"up": "a"}),
            Node("c", _write("c"), 1, {}, {"up": "b"}, epoch=1),
            Node("c", _write("c2"), 1, {}, {"up": "c@1"}, epoch=2)]


def run(tmp_path, nodes, force=None):
    CALLS.clear()
    return Runner(tmp_path, nodes, lambda node: None).run(force)


def test_keys_change_exactly_with_their_inputs():
    base = compute_keys(make_nodes())
    assert base == compute_keys(make_nodes())
    changed_b = compute_keys(make_nodes(b_value=3))
    assert changed_b["a"] == base["a"] and changed_b["b"] != base["b"] and changed_b["c@1"] != base["c@1"]
    changed_input = compute_keys(make_nodes(external=("x", 1, 3)))
    assert all(changed_input[k] != base[k] for k in base)
    assert base["c@1"] != base["c@2"]  # per-epoch nodes have their own keys


def test_rerun_reuses_everything_and_logs_it(tmp_path, caplog):
    run(tmp_path, make_nodes())
    assert CALLS == ["a", "b", "c", "c2"]
    with caplog.at_level(logging.INFO, logger="tfvpr"):
        run(tmp_path, make_nodes())
    assert CALLS == []
    assert sum("reused" in r.getMessage() for r in caplog.records) == 4


def test_changed_parameter_reruns_only_downstream(tmp_path):
    run(tmp_path, make_nodes())
    run(tmp_path, make_nodes(b_value=5))
    assert CALLS == ["b", "c", "c2"]


def test_entry_without_manifest_is_redone(tmp_path):
    runner = Runner(tmp_path, make_nodes(), lambda node: None)
    runner.run()
    entry = runner.entry(runner.nodes[1])
    (entry / "manifest.json").unlink()
    CALLS.clear()
    runner.run()
    assert CALLS == ["b"]  # downstream keys did not change, so their entries are still valid


def test_altered_file_is_detected_and_redone(tmp_path, caplog):
    runner = Runner(tmp_path, make_nodes(), lambda node: None)
    runner.run()
    entry = runner.entry(runner.nodes[0])
    path = entry / "a.txt"
    text = path.read_text()
    path.write_text(text.replace("1", "9"))  # same size, other bytes
    assert "checksum" in entry_problem(entry)
    CALLS.clear()
    with caplog.at_level(logging.WARNING, logger="tfvpr"):
        runner.run()
    assert CALLS == ["a"]
    assert any("redoing" in r.getMessage() for r in caplog.records)
    path.write_text("x")
    assert "truncated" in entry_problem(entry)


def test_killed_stage_leaves_no_entry(tmp_path):
    def boom(conf, inputs, out, env):
        (out / "half.txt").write_text("half")
        raise RuntimeError("killed")

    nodes = make_nodes()
    nodes[1] = Node("b", boom, 1, {"v": 2}, {"up": "a"})
    runner = Runner(tmp_path, nodes, lambda node: None)
    with pytest.raises(RuntimeError):
        runner.run()
    assert entry_problem(runner.entry(nodes[1])) is not None
    assert not runner.entry(nodes[1]).exists()
    CALLS.clear()
    Runner(tmp_path, make_nodes(), lambda node: None).run()
    assert CALLS == ["b", "c", "c2"]


def test_force_reruns_stage_and_downstream(tmp_path):
    run(tmp_path, make_nodes())
    run(tmp_path, make_nodes(), force={"b"})
    assert CALLS == ["b", "c", "c2"]
    assert downstream_of(make_nodes(), {"c"}) == {"c@1", "c@2"}
    with pytest.raises(PipelineError, match="no planned stage"):
        run(tmp_path, make_nodes(), force={"nope"})


def test_status_done_stale_missing(tmp_path):
    Runner(tmp_path, make_nodes(), lambda node: None).run()
    rows = dict((i, s) for i, s, _ in Runner(tmp_path, make_nodes(b_value=7), lambda n: None).status())
    assert rows == {"a": "done", "b": "stale", "c@1": "stale", "c@2": "stale"}
    fresh = dict((i, s) for i, s, _ in Runner(tmp_path / "other", make_nodes(), lambda n: None).status())
    assert set(fresh.values()) == {"missing"}


def test_lock_keeps_a_second_run_out_and_takes_over_stale(tmp_path):
    with RunLock(tmp_path):
        with pytest.raises(PipelineError) as info:
            RunLock(tmp_path).acquire()
        assert info.value.exit_code == EXIT_LOCKED
    # a lock left by a dead process is taken over
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / "lock").write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename}))
    lock = RunLock(tmp_path)
    lock.acquire()
    assert json.loads((tmp_path / "lock").read_text())["pid"] == os.getpid()
    lock.release()
    assert not (tmp_path / "lock").exists()


def test_disk_full_is_a_clean_error_and_cache_stays_consistent(tmp_path):
    def full(conf, inputs, out, env):
        raise OSError(28, "No space left on device", str(out / "big.npy"))

    nodes = make_nodes()
    nodes[1] = Node("b", full, 1, {"v": 2}, {"up": "a"})
    with pytest.raises(PipelineError, match="No space left on device") as info:
        Runner(tmp_path, nodes, lambda node: None).run()
    assert "big.npy" in str(info.value) and info.value.exit_code == 2
    CALLS.clear()
    Runner(tmp_path, make_nodes(), lambda node: None).run()
    assert CALLS == ["b", "c", "c2"]
