"""Report figures and HTML: files exist, PNGs are real pictures, HTML embeds them."""
from __future__ import annotations

import base64
import re

import numpy as np
import pytest

from schemas.errors import PipelineError
from stages.evaluation.report import (plot_edges, plot_metric_curves, plot_query_examples,
                           plot_trajectory_values, write_html_report)
from tests.conftest import SMALL_RUN_SETTINGS


def loop_trajectory(n=120):
    t = np.linspace(0, 2 * np.pi, n)
    return np.column_stack([10 * np.cos(t), 6 * np.sin(2 * t), np.zeros(n)])


def read_png(path):
    import matplotlib.image as mpimg

    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return mpimg.imread(path)


def assert_non_trivial(path, min_bytes=5000):
    assert path.is_file() and path.stat().st_size > min_bytes
    img = read_png(path)
    assert img.shape[0] > 100 and img.shape[1] > 100
    assert img[..., :3].std() > 0.05  # not a blank canvas
    return img


def has_colour(img, rgb, tol=0.12):
    return bool((np.abs(img[..., :3] - np.asarray(rgb)).max(axis=2) < tol).any())


def test_trajectory_values_shows_values_and_grey_nan(tmp_path):
    positions = loop_trajectory()
    values = np.linspace(0, 1, len(positions))
    values[::7] = np.nan
    img = assert_non_trivial(plot_trajectory_values(tmp_path / "r10.png", positions, values,
                                                    "per-frame Recall@10",
                                                    value_range=(0.0, 1.0)))
    assert has_colour(img, (0.6, 0.6, 0.6), tol=0.03)  # nan frames in grey
    # all-nan values still plot (a trajectory with no queries)
    assert_non_trivial(plot_trajectory_values(tmp_path / "none.png", positions,
                                              np.full(len(positions), np.nan), "HD"), 3000)


def test_edges_green_and_red(tmp_path):
    positions = loop_trajectory()
    pairs = np.array([[0, 60], [10, 70], [20, 100], [30, 31]])
    correct = np.array([True, True, False, False])
    img = assert_non_trivial(plot_edges(tmp_path / "edges.png", positions, pairs, correct, "edges"))
    assert has_colour(img, (0.17, 0.63, 0.17))  # tab:green
    assert has_colour(img, (0.84, 0.15, 0.16))  # tab:red
    with pytest.raises(ValueError):
        plot_edges(tmp_path / "bad.png", positions, pairs, correct[:2], "edges")


def test_metric_curves(tmp_path):
    curves = {"recall@1": [0.2, 0.35, 0.5, 0.55], "hd_mean": [0.05, 0.1, 0.2, 0.22]}
    assert_non_trivial(plot_metric_curves(tmp_path / "curves.png", curves, "per epoch"))


def test_query_examples_point_clouds_and_panoramas(tmp_path):
    rng = np.random.default_rng(0)

    def cloud():
        angles = rng.uniform(0, 2 * np.pi, 800)
        radius = rng.uniform(3, 20, 800)
        return np.column_stack([radius * np.cos(angles), radius * np.sin(angles),
                                np.zeros(800)]).astype(np.float32)

    queries = [cloud(), cloud()]
    retrieved = [[cloud(), cloud(), cloud()], [cloud(), cloud(), cloud()]]
    correct = [[True, False, True], [False, False, True]]
    img = assert_non_trivial(plot_query_examples(tmp_path / "q_pc.png", queries, retrieved,
                                                 correct))
    assert has_colour(img, (0.17, 0.63, 0.17)) and has_colour(img, (0.84, 0.15, 0.16))

    def pano():
        strip = np.zeros((32, 256, 3), dtype=np.uint8)
        strip[:, :, 0] = np.linspace(0, 255, 256, dtype=np.uint8)[None, :]
        strip[8:24, rng.integers(0, 200):, 2] = 200
        return strip

    assert_non_trivial(plot_query_examples(tmp_path / "q_pano.png", [pano()], [[pano(), pano()]],
                                           [[True, False]]))
    with pytest.raises(ValueError):
        plot_query_examples(tmp_path / "bad.png", [np.zeros((8, 8, 3))], [[]], [[]])


def test_html_report_embeds_images_and_tables(tmp_path):
    png = plot_metric_curves(tmp_path / "curves.png", {"recall@1": [0.1, 0.4]}, "curves")
    metrics = {
        "recall@1": 0.4123456, "n_queries": 120, "note": "<b>escaped</b>",
        "per_frame_hd": np.linspace(0, 1, 500),
        "edges": {"precision": 0.9, "n_edges": 10},
    }
    tables = [("verified edges", [{"src": 1, "dst": 40, "score": 0.93}, {"src": 2, "dst": 41}])]
    path = write_html_report(tmp_path / "report.html", "TF-VPR report", metrics, [png], tables)
    text = path.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>") and "TF-VPR report" in text
    embedded = re.findall(r"data:image/png;base64,([A-Za-z0-9+/=]+)", text)
    assert len(embedded) == 1 and base64.b64decode(embedded[0]) == png.read_bytes()
    assert "0.4123" in text and "<td>120</td>" in text
    assert "&lt;b&gt;escaped&lt;/b&gt;" in text and "<b>escaped</b>" not in text
    assert "array of 500" in text  # per-frame arrays summarised, not dumped
    assert "<h2>edges</h2>" in text and "<h2>verified edges</h2>" in text
    assert "<td>40</td>" in text and "0.93" in text
    assert "src=\"http" not in text and "src='http" not in text  # self-contained
    with pytest.raises(PipelineError, match="missing.png"):
        write_html_report(tmp_path / "r2.html", "t", {}, [tmp_path / "missing.png"], [])


# --------------------------------------------------------------------------- report.html in a real browser
def chromium_binary():
    import shutil

    return next((shutil.which(name) for name in ("chromium", "chromium-browser", "google-chrome")
                 if shutil.which(name)), None)


IMAGE_PROBE = ("<script>window.addEventListener('load', () => {"
               "const r = [...document.images].map(i => [i.complete, i.naturalWidth, i.naturalHeight]);"
               "const p = document.createElement('pre'); p.id = 'imgcheck'; p.textContent = JSON.stringify(r);"
               "document.body.appendChild(p);});</script>")


def images_in_browser(html_path, tmp_path):
    """[(complete, naturalWidth, naturalHeight)] of every <img>, as headless Chromium decoded them."""
    import json
    import subprocess

    binary = chromium_binary()
    if binary is None:
        pytest.skip("no chromium binary on PATH (scripts/bootstrap.sh installs Debian's chromium as root)")
    probe = tmp_path / "probe.html"
    probe.write_text(html_path.read_text(encoding="utf-8").replace("</body>", IMAGE_PROBE + "</body>"),
                     encoding="utf-8")
    result = subprocess.run([binary, "--headless", "--no-sandbox", "--disable-gpu", "--user-data-dir="
                             + str(tmp_path / "profile"), "--virtual-time-budget=10000", "--dump-dom",
                             probe.as_uri()], capture_output=True, text=True, timeout=120)
    found = re.search(r"<pre id=\"imgcheck\">(.*?)</pre>", result.stdout, re.S)
    assert found, f"chromium printed no image check (rc {result.returncode}): {result.stderr[-800:]}"
    return json.loads(found.group(1))


def assert_report_renders(run_dir, tmp_path, min_images):
    page = run_dir / "report" / "report.html"
    text = page.read_text(encoding="utf-8")
    assert "src='http" not in text and "src=\"http" not in text  # self-contained: every picture inline
    embedded = re.findall(r"data:image/png;base64,([A-Za-z0-9+/=]+)", text)
    assert len(embedded) >= min_images
    images = images_in_browser(page, tmp_path)
    assert len(images) == len(embedded)
    broken = [i for i, (complete, w, h) in enumerate(images) if not (complete and w > 100 and h > 50)]
    assert not broken, f"images {broken} did not decode in chromium: {images}"
    return text


def test_report_of_a_run_with_ground_truth_renders_in_chromium(small_lidar_run, tmp_path):
    text = assert_report_renders(small_lidar_run, tmp_path, min_images=9)
    for heading in ("Overview", "Edges, frame x frame", "Verification scores", "stage times",
                    "Closures: the best and worst", "Dropped and unverifiable frames", "Against ground truth"):
        assert heading in text, heading
    assert "ate odometry [m]" in text and "ate optimized [m]" in text
    assert (small_lidar_run / "report" / "metrics.json").is_file()


def test_broken_image_is_caught_by_the_browser_check(small_lidar_run, tmp_path):
    page = tmp_path / "report.html"
    text = (small_lidar_run / "report" / "report.html").read_text(encoding="utf-8")
    page.write_text(text.replace("data:image/png;base64,iVBOR", "data:image/png;base64,AAAAA", 1), encoding="utf-8")
    images = images_in_browser(page, tmp_path)
    assert sum(1 for complete, w, h in images if w == 0) == 1


def test_metric_curves_have_whole_number_epoch_ticks(tmp_path):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    seen = {}
    original = plt.Figure.savefig

    def capture(fig, *args, **kwargs):
        seen.setdefault("ticks", []).append(list(fig.axes[0].get_xticks()))
        return original(fig, *args, **kwargs)

    plt.Figure.savefig = capture
    try:
        plot_metric_curves(tmp_path / "c.png", {"recall@1": [0.2, 0.4]}, "two epochs", epochs=[1, 2])
        plot_metric_curves(tmp_path / "d.png", {"recall@1": [0.2]}, "one epoch")
    finally:
        plt.Figure.savefig = original
    assert seen["ticks"] == [[1.0, 2.0], [1.0]], seen  # today's bug: 2 epochs drawn on 0.0 ... 1.0


@pytest.fixture(scope="module")
def run_without_ground_truth(sim_lidar, tmp_path_factory):
    """The simulated scans without poses.txt, the default variant (calibrate, verify, consistency), 2 epochs."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    dataset = tmp_path_factory.mktemp("nogt") / "nogt"
    (dataset / "scans").mkdir(parents=True)
    for scan in sorted((sim_lidar / "scans").iterdir()):
        (dataset / "scans" / scan.name).symlink_to(scan)
    run_dir = tmp_path_factory.mktemp("nogt-run") / "run"
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(dataset), "--out", str(run_dir),
                             "--epochs", "2", *SMALL_RUN_SETTINGS, "--set", "run.torch_threads=1"],
                            capture_output=True, text=True, cwd=root, timeout=900,
                            env=dict(os.environ, PYTHONPATH=str(root)))
    assert result.returncode == 0, result.stderr
    return run_dir, result


def test_a_run_without_ground_truth_gets_a_report(run_without_ground_truth, tmp_path):
    run_dir, result = run_without_ground_truth
    assert "evaluate skipped" in result.stderr and "report/report.html" in result.stderr
    assert "report:" in result.stdout
    text = assert_report_renders(run_dir, tmp_path, min_images=6)  # closures drawn: verification accepted some
    assert "Against ground truth" not in text and not (run_dir / "report" / "metrics.json").exists()
    assert "Closures: the best and worst" in text and "stage times" in text
    assert "ingest" in text and "verify@1" in text  # stage times name the nodes


def test_a_panorama_run_draws_matched_keypoints(sim_panorama, tmp_path_factory, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    run_dir = tmp_path_factory.mktemp("pano-run") / "run"
    # one epoch verifies the same 106 closures as two here (31 s against 42 s); the drawing is what is tested
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(sim_panorama), "--out", str(run_dir),
                             "--epochs", "1", "--set", "train.queries_per_batch=8", "--set", "run.torch_threads=1",
                             "--quiet"], capture_output=True, text=True, cwd=root, timeout=900,
                            env=dict(os.environ, PYTHONPATH=str(root)))
    assert result.returncode == 0, result.stderr
    text = assert_report_renders(run_dir, tmp_path, min_images=9)
    assert "matched ORB keypoints" in text and "(top)" not in text  # the figure, not an empty note
    assert (run_dir / "report" / "closures.png").stat().st_size > 20_000
