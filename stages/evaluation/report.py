"""Visual evaluation report: PNG figures (matplotlib, Agg backend) and one self-contained HTML file.

matplotlib is imported inside the functions so that importing this module stays cheap and never
needs a display.
"""
from __future__ import annotations

import base64
import html
import math
import numbers
from pathlib import Path

import numpy as np

from schemas.errors import PipelineError
from stages.io.atomic import atomic_write


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path_png) -> Path:
    path = Path(path_png)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight"))
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _xy(positions) -> np.ndarray:
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] < 2:
        raise ValueError(f"positions must be (N, 2|3), got {positions.shape}")
    return positions[:, :2]


def plot_trajectory_values(path_png, positions, values, title: str, *,
                           value_range: tuple[float, float] | None = None) -> Path:
    """Trajectory (x, y) with each frame coloured by its value; frames with nan are grey.

    value_range fixes the colour scale (e.g. (0, 1) for recall and HD, comparable across runs);
    by default it spans the values."""
    plt = _pyplot()
    xy = _xy(positions)
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    known = np.isfinite(values)
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(xy[:, 0], xy[:, 1], color="0.85", lw=0.8, zorder=1)
    ax.scatter(xy[~known, 0], xy[~known, 1], s=6, color="0.6", label="no value", zorder=2)
    if known.any():
        vmin, vmax = value_range or (float(values[known].min()), float(values[known].max()))
        if vmin == vmax:
            vmin, vmax = min(vmin, 0.0), max(vmax, 1.0)
        sc = ax.scatter(xy[known, 0], xy[known, 1], c=values[known], s=10, cmap="viridis",
                        vmin=vmin, vmax=vmax, zorder=3)
        fig.colorbar(sc, ax=ax, shrink=0.8)
    if (~known).any():
        ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    return _save(fig, path_png)


def draw_edge_groups(ax, xy: np.ndarray, groups) -> None:
    """Edges between frame positions, one coloured group each: groups of (pairs (K, 2), colour, label,
    zorder); empty groups are left out of the plot and its legend."""
    from matplotlib.collections import LineCollection

    for pairs, colour, label, zorder in groups:
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if len(pairs):
            segments = np.stack([xy[pairs[:, 0]], xy[pairs[:, 1]]], axis=1)
            ax.add_collection(LineCollection(segments, colors=colour, linewidths=0.9, alpha=0.8, zorder=zorder,
                                             label=f"{label} ({len(pairs)})"))


def finish_map_axes(ax, title: str) -> None:
    """Title, metre labels and an equal aspect for a top view whose extent the edges set too."""
    ax.set_title(title)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()


def plot_edges(path_png, positions, pairs, correct, title: str) -> Path:
    """Trajectory with edges drawn between frame positions: green when correct, red when wrong."""
    plt = _pyplot()

    xy = _xy(positions)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    correct = np.asarray(correct, dtype=bool).reshape(-1)
    if correct.shape[0] != pairs.shape[0]:
        raise ValueError(f"{pairs.shape[0]} edges but {correct.shape[0]} correctness flags")
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(xy[:, 0], xy[:, 1], color="0.5", lw=0.8, zorder=1)
    draw_edge_groups(ax, xy, ((pairs[correct], "tab:green", "correct", 2), (pairs[~correct], "tab:red", "wrong", 3)))
    if len(pairs):
        ax.legend(loc="best", fontsize=8)
    finish_map_axes(ax, title)
    return _save(fig, path_png)


def plot_metric_curves(path_png, per_epoch: dict[str, list[float]], title: str,
                       epochs: list[int] | None = None) -> Path:
    """One line per metric, value against epoch (1, 2, ... unless given), whole-number epoch ticks."""
    plt = _pyplot()
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, series in per_epoch.items():
        series = np.asarray(series, dtype=np.float64)
        xs = np.arange(1, len(series) + 1) if epochs is None else np.asarray(epochs[:len(series)])
        ax.plot(xs, series, marker="o", label=name)
    shown = (np.asarray(epochs) if epochs is not None
             else np.arange(1, max([len(v) for v in per_epoch.values()] + [1]) + 1))
    if len(shown) <= 20:  # one tick per epoch (a single epoch too: a locator would give 0.95 ... 1.05)
        ax.set_xticks(shown)
        ax.set_xlim(shown.min() - 0.5, shown.max() + 0.5)
    else:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("value")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if per_epoch:
        ax.legend(loc="best", fontsize=8)
    return _save(fig, path_png)


def _draw_view(ax, view) -> None:
    view = np.asarray(view)
    if view.ndim == 3 and view.shape[2] == 3 and view.dtype == np.uint8:
        ax.imshow(view, aspect="auto")
    elif view.ndim == 2 and 2 <= view.shape[1] <= 4:  # x, y[, z[, intensity]]
        ax.scatter(view[:, 0], view[:, 1], s=0.5, c="k")
        ax.plot([0], [0], marker=">", color="tab:blue", ms=6)  # the sensor, x forward (right)
        ax.set_aspect("equal", adjustable="datalim")
    else:
        raise ValueError(f"a view is an (M, 3) point cloud or an (H, W, 3) uint8 image, "
                         f"got {view.shape} {view.dtype}")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_query_examples(path_png, query_views: list, retrieved_views: list[list],
                        correct: list[list[bool]]) -> Path:
    """One row per query: the query view, then its retrievals framed green (correct) / red (wrong).

    A view is an (M, 3) point cloud (drawn from above) or an (H, W, 3) uint8 panorama strip.
    """
    plt = _pyplot()
    n_rows = max(len(query_views), 1)
    n_cols = 1 + max([len(r) for r in retrieved_views] + [0])
    panorama = any(np.asarray(v).ndim == 3 for v in query_views)
    cell_w, cell_h = (3.6, 1.2) if panorama else (2.2, 2.2)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(cell_w * n_cols, cell_h * n_rows + 0.3),
                             squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for r, query in enumerate(query_views):
        ax = axes[r, 0]
        ax.axis("on")
        _draw_view(ax, query)
        ax.set_title(f"query {r}", fontsize=8)
        for c, view in enumerate(retrieved_views[r] if r < len(retrieved_views) else []):
            ax = axes[r, c + 1]
            ax.axis("on")
            _draw_view(ax, view)
            ok = bool(correct[r][c])
            colour = "tab:green" if ok else "tab:red"
            for spine in ax.spines.values():
                spine.set_edgecolor(colour)
                spine.set_linewidth(3)
            ax.set_title(f"top {c + 1}: {'correct' if ok else 'wrong'}", fontsize=8, color=colour)
    return _save(fig, path_png)


# --------------------------------------------------------------------------- HTML
_STYLE = """
body { font-family: sans-serif; margin: 2em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em 0; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: left; }
th { background: #eee; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0; }
figure { margin: 0 0 1.5em 0; }
"""


def _format_value(value) -> str:
    if isinstance(value, bool | np.bool_):
        return str(bool(value))
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        value = float(value)
        return "nan" if math.isnan(value) else f"{value:.4g}"
    if isinstance(value, np.ndarray | list | tuple):
        arr = np.asarray(value)
        if arr.size > 8:  # per-frame arrays: a summary, the figures show them
            if np.issubdtype(arr.dtype, np.number):
                return f"array of {arr.size}, mean {np.nanmean(arr):.4g}"
            return f"array of {arr.size}"
        return ", ".join(_format_value(v) for v in arr.tolist())
    return str(value)


def _metrics_tables(metrics: dict) -> list[tuple[str, list[dict]]]:
    """Flat metrics as one table; each nested dict as its own table."""
    flat = [{"metric": k, "value": v} for k, v in metrics.items() if not isinstance(v, dict)]
    tables = [("Metrics", flat)] if flat else []
    for key, value in metrics.items():
        if isinstance(value, dict):
            rows = [{"metric": k, "value": v} for k, v in value.items() if not isinstance(v, dict)]
            tables.append((str(key), rows))
            tables.extend((f"{key} / {title}", rows2)
                          for title, rows2 in _metrics_tables(
                              {k: v for k, v in value.items() if isinstance(v, dict)}))
    return tables


def _html_table(title: str, rows: list[dict]) -> str:
    columns: list[str] = []
    for row in rows:
        columns.extend(str(k) for k in row if str(k) not in columns)
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_format_value(row.get(c, '')))}</td>" for c in columns)
        + "</tr>" for row in rows)
    return f"<h2>{html.escape(title)}</h2>\n<table><tr>{head}</tr>{body}</table>\n"


def write_html_report(path_html, title: str, metrics: dict, images: list[Path],
                      tables: list[tuple[str, list[dict]]]) -> Path:
    """One self-contained HTML page: metrics (nested dicts become their own tables), the PNG
    images embedded as base64 data URIs (captioned by file name), then the given tables."""
    parts = [f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>{html.escape(title)}"
             f"</title><style>{_STYLE}</style></head><body>\n<h1>{html.escape(title)}</h1>\n"]
    for table_title, rows in _metrics_tables(metrics):
        parts.append(_html_table(table_title, rows))
    for image in images:
        image = Path(image)
        try:
            data = base64.b64encode(image.read_bytes()).decode("ascii")
        except OSError as exc:
            raise PipelineError(f"cannot read report image ({exc.strerror or exc})",
                                where=image) from exc
        parts.append(f"<figure><img alt='{html.escape(image.name)}' "
                     f"src='data:image/png;base64,{data}'>"
                     f"<figcaption>{html.escape(image.stem)}</figcaption></figure>\n")
    for table_title, rows in tables:
        parts.append(_html_table(table_title, rows))
    parts.append("</body></html>\n")
    text = "".join(parts)
    path = Path(path_html)
    atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
    return path


def embed_png(image: Path) -> str:
    """An <img> with the PNG inline (base64 data URI), so the page needs no other file."""
    image = Path(image)
    try:
        data = base64.b64encode(image.read_bytes()).decode("ascii")
    except OSError as exc:
        raise PipelineError(f"cannot read report image ({exc.strerror or exc})", where=image) from exc
    return f"<img alt='{html.escape(image.name)}' src='data:image/png;base64,{data}'>"


def write_sections_report(path_html, title: str, sections: list[dict]) -> Path:
    """One self-contained HTML page of sections: dicts with heading, and optional notes (paragraphs),
    images ((path, caption) pairs, embedded as base64 PNG) and tables ((title, rows) as in write_html_report)."""
    parts = [f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>{html.escape(title)}"
             f"</title><style>{_STYLE}</style></head><body>\n<h1>{html.escape(title)}</h1>\n"]
    for section in sections:
        parts.append(f"<section><h2>{html.escape(section['heading'])}</h2>\n")
        parts.extend(f"<p>{html.escape(note)}</p>\n" for note in section.get("notes", ()))
        for image, caption in section.get("images", ()):
            parts.append(f"<figure>{embed_png(image)}<figcaption>{html.escape(caption)}</figcaption></figure>\n")
        for table_title, rows in section.get("tables", ()):
            parts.append(_html_table(table_title, rows).replace("<h2>", "<h3>").replace("</h2>", "</h3>"))
        parts.append("</section>\n")
    parts.append("</body></html>\n")
    text = "".join(parts)
    path = Path(path_html)
    atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
    return path
