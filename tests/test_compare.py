"""`tfvpr-pipeline compare`: tables of final metrics and the paper's ablation layout from run directories.

The runs here are written by hand in the layout the evaluate stage writes (tests/test_exports.py checks
compare on real runs); the command itself runs through the real CLI."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.compare import ABLATION_ROWS, read_runs, render_markdown
from stages.io.formats import frames_schema

ROOT = Path(__file__).resolve().parents[1]


def cli(*args):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=120)


def make_run(path: Path, variant: str, dataset: str = "town", epochs: int = 3, recall1: float | None = 0.5,
             hd_diverse: float = 0.25, poses: bool = True) -> Path:
    """A run directory as the pipeline leaves it: run.json, and report/metrics.json when evaluated
    (recall1 None = not evaluated; then export/frames.parquet says whether the dataset had poses)."""
    path.mkdir(parents=True)
    info = {"dataset": f"/data/{dataset}", "modality": "lidar", "frames": 100, "variant": variant,
            "config": {"run": {"epochs": epochs, "variant": variant, "seed": 0}}}
    (path / "run.json").write_text(json.dumps(info))
    if recall1 is not None:
        final = {"recall@1": recall1, "recall@5": min(recall1 + 0.2, 1.0), "recall@10": min(recall1 + 0.3, 1.0),
                 "hd_mean": 0.125, "hd_mean_diverse_gt": hd_diverse, "n_queries": 40,
                 "n_without_ground_truth": 60, "n_diverse_gt": 30}
        metrics = {"final": final, "per_epoch": [],
                   "edges": {"verified": {"precision": 0.9, "n_edges": 37, "n_correct": 33},
                             "retrieved": {"precision": 0.1, "n_edges": 200, "n_correct": 20}},
                   "revisit_coverage": {"verified": {"share": 0.75, "n_revisit_queries": 40, "n_covered": 30},
                                        "verified_or_retrieved": {"share": 0.8, "n_revisit_queries": 40,
                                                                  "n_covered": 32}},
                   "settings": {"radius": 3.0, "exclude_window": 30, "variant": variant, "frames": 100}}
        (path / "report").mkdir()
        (path / "report" / "metrics.json").write_text(json.dumps(metrics))  # NaN stays NaN, as evaluate writes it
    else:
        (path / "export").mkdir()
        gt = [1.0] * 3 if poses else [None] * 3
        frames = pa.table({"frame": [0, 1, 2], "source": ["a", "b", "c"], "run": [0, 0, 0],
                           "timestamp": [None] * 3, "gt_x": gt, "gt_y": gt, "gt_z": gt, "gt_yaw": gt},
                          schema=frames_schema())
        pq.write_table(frames, path / "export" / "frames.parquet")
    return path


def table_rows(markdown: str, section: str) -> list[list[str]]:
    """Data rows of the first table after the line `section`."""
    lines = markdown.splitlines()
    start = lines.index(section)
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.startswith("| ") and not line.startswith("|---"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows[1:]  # without the header


def test_metrics_table_shows_every_metric_in_percent(tmp_path):
    run = make_run(tmp_path / "a", "tfvpr", recall1=0.4567)
    text = render_markdown(read_runs([run]))
    rows = table_rows(text, "# Run comparison")
    assert rows == [["a", "town", "tfvpr", "3", "45.7", "65.7", "75.7", "12.5", "25.0", "90.0", "37", "75.0"]]


def test_ablation_rows_follow_the_paper_order_whatever_the_argument_order(tmp_path):
    variants = ["supervised", "tfvpr", "sptm+f", "sptm", "sptm+a"]
    runs = [make_run(tmp_path / v.replace("+", "_"), v, recall1=0.1 * (i + 1)) for i, v in enumerate(variants)]
    text = render_markdown(read_runs(runs))
    rows = table_rows(text, "## Ablation: town")
    assert [r[0] for r in rows] == list(ABLATION_ROWS.values()) == ["SPTM", "+A", "+F", "+A+F (TF-VPR)",
                                                                  "supervised"]
    by_label = {r[0]: r for r in rows}
    assert by_label["SPTM"][2] == "40.0" and by_label["supervised"][2] == "10.0"  # R@1 stays with its run
    # the all-runs table keeps the order the user gave
    assert [r[2] for r in table_rows(text, "# Run comparison")] == variants


def test_runs_without_metrics_are_named_with_the_reason(tmp_path):
    evaluated = make_run(tmp_path / "with", "tfvpr")
    no_poses = make_run(tmp_path / "noposes", "sptm", recall1=None, poses=False)
    unevaluated = make_run(tmp_path / "halfway", "sptm+a", recall1=None, poses=True)
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "run.json").write_text(json.dumps({"dataset": "/data/town", "variant": "sptm+f",
                                                     "config": {"run": {"epochs": 3}}}))
    text = render_markdown(read_runs([evaluated, no_poses, unevaluated, unfinished]))
    assert "- noposes: no metrics: the dataset has no ground-truth poses (evaluation skipped)" in text
    assert "- halfway: no metrics: the evaluate stage has not finished" in text
    assert "- unfinished: no metrics: the run has not finished (no export/)" in text
    rows = {r[0]: r for r in table_rows(text, "# Run comparison")}
    assert set(rows["noposes"][4:]) == {"—"} and rows["noposes"][2] == "sptm"
    assert [r[0] for r in table_rows(text, "## Ablation: town")] == ["+A+F (TF-VPR)"]


def test_several_datasets_and_repeated_variants(tmp_path):
    runs = [make_run(tmp_path / "k1", "tfvpr", dataset="kitti", epochs=1),
            make_run(tmp_path / "k3", "tfvpr", dataset="kitti", epochs=3),
            make_run(tmp_path / "h", "sptm", dataset="habitat"),
            make_run(tmp_path / "x" / "k1", "sptm", dataset="kitti")]  # same folder name as the first run
    text = render_markdown(read_runs(runs))
    kitti = table_rows(text, "## Ablation: kitti")
    assert [r[0] for r in kitti] == ["SPTM", f"+A+F (TF-VPR) ({tmp_path / 'k1'})", "+A+F (TF-VPR) (k3)"]
    assert [r[1] for r in kitti] == ["3", "1", "3"]
    assert [r[0] for r in table_rows(text, "## Ablation: habitat")] == ["SPTM"]
    names = [r[0] for r in table_rows(text, "# Run comparison")]
    assert names == [str(tmp_path / "k1"), "k3", "h", str(tmp_path / "x" / "k1")]


def test_nan_metrics_read_as_not_applicable(tmp_path):
    run = make_run(tmp_path / "a", "tfvpr", hd_diverse=math.nan)  # no query had diverse ground truth
    row = table_rows(render_markdown(read_runs([run])), "# Run comparison")[0]
    assert row[8] == "n/a" and row[7] == "12.5"


def test_cli_prints_the_tables_and_writes_markdown(tmp_path):
    runs = [make_run(tmp_path / "base", "sptm", recall1=0.2), make_run(tmp_path / "ours", "tfvpr", recall1=0.6)]
    out = tmp_path / "reports" / "compare.md"
    result = cli("compare", *runs, "--out", out)
    assert result.returncode == 0, result.stderr
    assert out.read_text() == render_markdown(read_runs(runs))
    for text in ("final metrics", "ablation: town", "SPTM", "+A+F (TF-VPR)", "20.0", "60.0"):
        assert text in result.stdout, text
    assert "…" not in result.stdout, "a piped table must not be cut"
    without = cli("compare", *runs)
    assert without.returncode == 0 and "final metrics" in without.stdout
    assert list(tmp_path.rglob("*.md")) == [out]


def test_a_folder_that_is_not_a_run_is_a_one_line_error(tmp_path):
    run = make_run(tmp_path / "ok", "tfvpr")
    stray = tmp_path / "stray"
    stray.mkdir()
    out = tmp_path / "compare.md"
    result = cli("compare", run, stray, "--out", out)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "not a run directory" in lines[0]
    assert str(stray) in lines[0] and not out.exists()
    broken = make_run(tmp_path / "broken", "tfvpr")
    (broken / "report" / "metrics.json").write_text("{not json")
    result = cli("compare", broken)
    assert result.returncode == 2 and "metrics.json" in result.stderr and "Traceback" not in result.stderr
