"""Loop closures drawn for a person to judge: the two verification clouds of a pair from above, one moved
into the other's frame by the edge's relative pose (LiDAR, 2D laser), or two panoramas with their matched
keypoints joined (PNG, matplotlib Agg)."""
from __future__ import annotations

import math

import numpy as np

from stages.evaluation.report import _pyplot, _save

MAX_POINTS = 4000  # per cloud and panel: enough to see walls line up, cheap to draw
MAX_LINES = 80  # keypoint matches drawn per panorama pair


def _thin(points: np.ndarray, seed: int) -> np.ndarray:
    if len(points) <= MAX_POINTS:
        return points
    return points[np.random.default_rng(seed).choice(len(points), MAX_POINTS, replace=False)]


def aligned_pair(cloud_a: np.ndarray, cloud_b: np.ndarray, relative_pose: np.ndarray) -> tuple:
    """(a's points, b's points moved into a's frame by the edge's pose Z = inv(X_a) @ X_b)."""
    pose = np.asarray(relative_pose, dtype=np.float64).reshape(4, 4)
    b = np.asarray(cloud_b, dtype=np.float64)[:, :3]
    return np.asarray(cloud_a, dtype=np.float64)[:, :3], b @ pose[:3, :3].T + pose[:3, 3]


def plot_cloud_overlays(path_png, items: list[dict], title: str) -> object:
    """items: dicts with a, b (frame numbers), cloud_a, cloud_b (M,3), relative_pose (4,4), label (str),
    good (bool: frame colour). a's points blue, b's (aligned) orange, seen from above in a's frame."""
    plt = _pyplot()
    cols = 4
    rows = max(1, math.ceil(len(items) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.3 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, item in zip(axes.ravel(), items):
        a, b = aligned_pair(item["cloud_a"], item["cloud_b"], item["relative_pose"])
        a, b = _thin(a, 0), _thin(b, 1)
        ax.axis("on")
        ax.scatter(a[:, 0], a[:, 1], s=1.2, c="tab:blue", linewidths=0)
        ax.scatter(b[:, 0], b[:, 1], s=0.5, c="tab:orange", linewidths=0, alpha=0.8)
        ax.plot([0], [0], marker="o", color="k", ms=3)
        reach = float(np.percentile(np.linalg.norm(a[:, :2], axis=1), 90)) if len(a) else 1.0
        ax.set_xlim(-reach, reach)  # the near structure, where a misalignment shows
        ax.set_ylim(-reach, reach)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        colour = "tab:green" if item.get("good", True) else "tab:red"
        for spine in ax.spines.values():
            spine.set_edgecolor(colour)
            spine.set_linewidth(2.5)
        ax.set_title(f"{item['a']} - {item['b']}: {item['label']}", fontsize=8, color=colour)
    if not items:
        axes[0, 0].text(0.5, 0.5, "no verified closures", ha="center", va="center")
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.25 / fig.get_figheight()))
    fig.suptitle(title, fontsize=10)
    return _save(fig, path_png)


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    return image if image.ndim == 2 else image[..., :3].mean(axis=2)


def plot_keypoint_matches(path_png, items: list[dict], title: str) -> object:
    """items: dicts with a, b, image_a, image_b (H,W[,3]), uv_a, uv_b (K,2 matched pixel positions in each
    image), label, good. One row per pair: a above b, a line per match."""
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    rows = max(1, len(items))
    fig, axes = plt.subplots(rows, 1, figsize=(9, 2.4 * rows), squeeze=False)
    for ax, item in zip(axes[:, 0], items):
        top, bottom = _gray(item["image_a"]), _gray(item["image_b"])
        h = top.shape[0]
        if bottom.shape[1] != top.shape[1]:  # draw both at a's width
            idx = np.linspace(0, bottom.shape[1] - 1, top.shape[1]).astype(int)
            bottom = bottom[:, idx]
        ax.imshow(np.vstack([top, bottom]), cmap="gray", aspect="auto")
        width = top.shape[1]
        uv_a, uv_b = np.asarray(item["uv_a"], float).reshape(-1, 2), np.asarray(item["uv_b"], float).reshape(-1, 2)
        n_matches = len(uv_a)
        if n_matches > MAX_LINES:  # an even subset: a wall of lines hides the images
            keep = np.linspace(0, n_matches - 1, MAX_LINES).astype(int)
            uv_a, uv_b = uv_a[keep], uv_b[keep]
        if len(uv_a):
            uv_a[:, 0] %= width  # the panorama wraps (keypoints found in the seam padding)
            uv_b[:, 0] %= width
            segments = np.stack([uv_a, uv_b + [0.0, h]], axis=1)
            ax.add_collection(LineCollection(segments, colors="yellow", linewidths=0.5, alpha=0.7))
        ax.set_xlim(0, width)
        ax.set_ylim(top.shape[0] + bottom.shape[0], 0)
        colour = "tab:green" if item.get("good", True) else "tab:red"
        ax.set_title(f"{item['a']} (top) - {item['b']} (bottom): {item['label'].replace(chr(10), ', ')}, "
                     f"{n_matches} matches"
                     + (f" ({MAX_LINES} drawn)" if n_matches > MAX_LINES else ""),
                     fontsize=8, color=colour)
        ax.set_xticks([])
        ax.set_yticks([])
    if not items:
        axes[0, 0].axis("off")
        axes[0, 0].text(0.5, 0.5, "no verified closures", ha="center", va="center")
    fig.tight_layout()  # no suptitle: the rows' titles are right under it (the page's heading says it)
    return _save(fig, path_png)
