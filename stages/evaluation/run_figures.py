"""Figures of a run that need no ground truth: the trajectory with its closures, the frame x frame edge
image, verification scores against their thresholds, edges per epoch and stage times (PNG, matplotlib Agg)."""
from __future__ import annotations

import numpy as np

from stages.evaluation.report import _pyplot, _save, _xy, draw_edge_groups, finish_map_axes

# frame x frame image classes, drawn in this order (later ones on top)
EDGE_CLASSES = (("temporal", "#9ecae1"), ("verification rejected", "#fdae6b"),
                ("verified", "#31a354"), ("consistency rejected", "#de2d26"))
MATRIX_MAX_BINS = 600  # longer runs are binned: one pixel per ceil(N / 600) frames


def _pairs(pairs) -> np.ndarray:
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


def plot_trajectory_closures(path_png, positions, consistent_pairs, rejected_pairs, unchecked_pairs,
                             title: str) -> object:
    """The trajectory (x, y) with the verified closures drawn between frame positions: consistent ones
    green, the ones the consistency stage rejected red, closures no consistency check judged blue."""
    plt = _pyplot()

    xy = _xy(positions)
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(xy[:, 0], xy[:, 1], color="0.45", lw=0.9, zorder=1, label="trajectory")
    ax.plot(xy[:1, 0], xy[:1, 1], "o", color="k", ms=4, zorder=4, label="first frame")
    draw_edge_groups(ax, xy, ((unchecked_pairs, "tab:blue", "verified (not checked)", 2),
                              (consistent_pairs, "tab:green", "consistent", 2),
                              (rejected_pairs, "tab:red", "rejected by consistency", 3)))
    ax.legend(loc="best", fontsize=8)
    finish_map_axes(ax, title)
    return _save(fig, path_png)


def plot_edge_matrix(path_png, n_frames: int, classes: dict[str, np.ndarray], title: str) -> object:
    """Frame x frame image: each pair (i, j) coloured by its class (EDGE_CLASSES), both triangles."""
    plt = _pyplot()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    step = max(1, -(-int(n_frames) // MATRIX_MAX_BINS))
    size = -(-int(n_frames) // step)
    image = np.zeros((size, size), dtype=np.int8)
    counts = {}
    for code, (name, _) in enumerate(EDGE_CLASSES, start=1):
        pairs = _pairs(classes.get(name, np.zeros((0, 2))))
        counts[name] = len(pairs)
        if len(pairs):
            a, b = pairs[:, 0] // step, pairs[:, 1] // step
            image[a, b] = code
            image[b, a] = code
    cmap = ListedColormap(["white"] + [colour for _, colour in EDGE_CLASSES])
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    ax.imshow(image, cmap=cmap, vmin=0, vmax=len(EDGE_CLASSES), interpolation="nearest", origin="upper",
              extent=(0, size * step, size * step, 0))
    ax.legend(handles=[Patch(color=colour, label=f"{name} ({counts[name]})") for name, colour in EDGE_CLASSES],
              loc="upper right", fontsize=8, framealpha=0.9)
    ax.set_xlabel("frame")
    ax.set_ylabel("frame")
    ax.set_title(title + (f" ({step} frames per pixel)" if step > 1 else ""))
    return _save(fig, path_png)


def plot_score_histograms(path_png, groups: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]],
                          score_name: str) -> object:
    """One panel per group (title, scores, thresholds, accepted): accepted and rejected scores stacked,
    the thresholds used drawn as lines (median solid, 5-95 % dashed when they vary per pair)."""
    plt = _pyplot()
    groups = [g for g in groups if len(g[1])] or [("no scored pairs", np.zeros(0), np.zeros(0), np.zeros(0))]
    fig, axes = plt.subplots(1, len(groups), figsize=(5.2 * len(groups), 3.8), squeeze=False)
    for ax, (title, scores, thresholds, accepted) in zip(axes[0], groups):
        scores = np.asarray(scores, dtype=np.float64)
        accepted = np.asarray(accepted, dtype=bool)
        finite = np.isfinite(scores)
        if finite.any():
            bins = np.histogram_bin_edges(scores[finite], bins=40)
            ax.hist([scores[finite & accepted], scores[finite & ~accepted]], bins=bins, stacked=True,
                    color=["tab:green", "tab:orange"],
                    label=[f"accepted ({int((finite & accepted).sum())})",
                           f"rejected ({int((finite & ~accepted).sum())})"])
        thresholds = np.asarray(thresholds, dtype=np.float64)
        thresholds = thresholds[np.isfinite(thresholds)]
        if len(thresholds):
            lo, mid, hi = np.percentile(thresholds, [5, 50, 95])
            ax.axvline(mid, color="k", lw=1.2, label=f"threshold (median {mid:.3g})")
            if hi - lo > 1e-9:
                ax.axvline(lo, color="k", lw=0.8, ls="--", label=f"threshold 5-95 % ({lo:.3g}-{hi:.3g})")
                ax.axvline(hi, color="k", lw=0.8, ls="--")
        ax.set_yscale("symlog", linthresh=1)
        ax.set_xlabel(score_name)
        ax.set_ylabel("pairs")
        ax.set_title(title, fontsize=10)
        ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    return _save(fig, path_png)


def integer_ticks(ax, axis: str = "x") -> None:
    from matplotlib.ticker import MaxNLocator

    (ax.xaxis if axis == "x" else ax.yaxis).set_major_locator(MaxNLocator(integer=True))


def plot_edges_per_epoch(path_png, epochs: list[int], series: dict[str, list[int]], title: str) -> object:
    """Counts per epoch (candidates, accepted, ...), whole-number epoch ticks."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    if epochs:
        width = 0.8 / max(len(series), 1)
        colours = {"candidates": "tab:blue", "accepted": "tab:green", "rejected": "tab:orange"}
        for k, (name, values) in enumerate(series.items()):
            xs = np.asarray(epochs, dtype=np.float64) - 0.4 + width * (k + 0.5)
            ax.bar(xs, values, width=width, label=name, color=colours.get(name))
        ax.set_yscale("symlog", linthresh=10)
        ax.legend(loc="best", fontsize=8)
        ax.set_xticks(epochs)
    else:
        ax.text(0.5, 0.5, "no expand / verify epochs in this run", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlabel("epoch")
    ax.set_ylabel("pairs")
    ax.set_title(title)
    ax.grid(True, axis="y", alpha=0.3)
    return _save(fig, path_png)


def plot_stage_times(path_png, names: list[str], seconds: list[float], title: str) -> object:
    """Horizontal bars: seconds per stage node, in pipeline order."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 0.6 + 0.28 * max(len(names), 1)))
    ys = np.arange(len(names))
    ax.barh(ys, seconds, color="tab:blue")
    ax.set_yticks(ys)
    ax.set_yticklabels(names, fontsize=8)
    ax.invert_yaxis()
    for y, s in zip(ys, seconds):
        ax.text(s, y, f" {s:.1f} s", va="center", fontsize=7)
    ax.set_xlabel("seconds")
    ax.set_title(title)
    ax.set_xlim(0, max(list(seconds) + [1.0]) * 1.18)
    return _save(fig, path_png)
