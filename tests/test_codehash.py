"""Code in the cache key: a stage's key digests its module and every project module it imports, so an
edited algorithm module reruns exactly the stages that use it (and what depends on them)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from pipeline import codehash
from tests.conftest import SMALL_RUN_SETTINGS

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "stages", "schemas")
SMALL = ["--epochs", "1", *SMALL_RUN_SETTINGS, "--set", "run.torch_threads=1", "--set", "run.workers=1"]


def copy_tree(dst: Path) -> Path:
    for name in PACKAGES:
        shutil.copytree(ROOT / name, dst / name, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def test_closures_follow_lazy_imports_and_stop_at_the_project():
    verify = codehash.module_closure("stages.verify")
    assert {"stages.verify", "stages.geometry.paircheck", "stages.geometry.icp", "stages.geometry.panorama",
            "stages", "stages.geometry"} <= verify.keys()  # icp and panorama are imported inside functions
    assert "stages.evaluation.metrics" not in verify and "stages.sim.world" not in verify
    assert all(name.split(".")[0] in codehash.PROJECT_PACKAGES for name in verify)
    assert "stages.evaluation.metrics" in codehash.module_closure("stages.evaluate")


def test_comments_keep_the_digest_and_code_changes_it(tmp_path):
    root = copy_tree(tmp_path)
    icp = root / "stages" / "geometry" / "icp.py"
    stages = ("stages.ingest", "stages.calibrate", "stages.verify", "stages.train", "stages.evaluate")

    def digests():
        codehash._module_info.cache_clear()
        return {name: codehash.code_digest(name, root) for name in stages}

    before = digests()
    assert before == {name: codehash.code_digest(name) for name in stages}  # same source, same digest
    icp.write_text(icp.read_text() + "\n# a comment and some blank lines\n\n\n")
    assert digests() == before
    icp.write_text(icp.read_text() + "\nEDITED_CONSTANT = 1\n")
    after = digests()
    changed = {name for name in stages if after[name] != before[name]}
    assert changed == {"stages.calibrate", "stages.verify"}


def _ran(stderr: str) -> list[str]:
    return [line.split()[0] for line in stderr.splitlines() if " ran in " in line]


def test_an_edited_helper_module_reruns_exactly_the_stages_that_use_it(lidar40, tmp_path):
    root = copy_tree(tmp_path / "tree")
    run_dir = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(root))

    def run() -> list[str]:
        result = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(lidar40),
                                 "--out", str(run_dir), *SMALL], capture_output=True, text=True, cwd=root, env=env,
                                timeout=600)
        assert result.returncode == 0, result.stderr
        return _ran(result.stderr)

    def edit(relative: str) -> None:
        path = root / relative
        path.write_text(path.read_text() + "\n\ndef _edited_by_the_test():\n    return 1\n")

    first = run()
    assert first[0] == "ingest" and "evaluate" in first
    assert run() == []  # nothing changed: everything reused
    edit("stages/evaluation/metrics.py")  # used by evaluate alone (the report reads evaluate's output)
    assert run() == ["evaluate", "report"]
    edit("stages/geometry/icp.py")  # the LiDAR pair check: calibrate and verify, then what reads their output
    upstream = ("ingest", "temporal", "describe", "train@1", "expand@1")  # read nothing calibrate or verify write
    assert run() == [node for node in first if node not in upstream]
    assert {"calibrate", "verify@1", "merge@1", "export", "evaluate"} <= set(first)
    edit("stages/sim/render.py")  # no stage imports the simulator
    assert run() == []
