"""Report figures and HTML: files exist, PNGs are real pictures, HTML embeds them."""
from __future__ import annotations

import base64
import re

import numpy as np
import pytest

from schemas.errors import PipelineError
from stages.evaluation.report import (plot_edges, plot_metric_curves, plot_query_examples,
                           plot_trajectory_values, write_html_report)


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
