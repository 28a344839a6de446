"""Training loop of TF-VPR: lazy triplet loss, one epoch over (query, positives, negatives) tuples drawn
from CSR label sets, batched embedding, Adam and resumable checkpoints.

All randomness of an epoch (query order, positive / negative draws, augmentation) comes from
numpy.random.default_rng(seed); the networks have no dropout and no batch statistics, so on the CPU an epoch
is a deterministic function of (weights, optimizer state, labels, seed).
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from schemas.errors import PipelineError
from stages.learning.nets import (RGB_MEAN, RGB_STD, atomic_write_bytes, backbone_of, load_into, load_state,
                                  network_spec, roll_azimuth, roll_fraction, rotate_yaw, shift_polar, turn_images)
from stages.learning.photometric import augment_light

# Sizes measured to train one epoch over 2,000 frames in well under 60 s on 2 CPU cores (bench/bench_train.py).
DEFAULT_QUERIES_PER_BATCH = 16
DEFAULT_POSITIVES_PER_QUERY = 2
DEFAULT_NEGATIVES_PER_QUERY = 8
DEFAULT_MARGIN = 0.2
DEFAULT_EMBED_BATCH = 64

_REJECTION_ROUNDS = 8  # random draws before falling back to enumerating all valid negatives


def lazy_triplet_loss(query: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor, margin: float,
                      pos_mask: torch.Tensor, neg_mask: torch.Tensor) -> torch.Tensor:
    """Lazy triplet loss on squared L2 distances.

    query (B, D), positives (B, P, D), negatives (B, Q, D); masks (B, P) / (B, Q) mark the real entries.
    Per query: the closest valid positive, then max over valid negatives of [margin + d(q,p) - d(q,n)]_+.
    Mean over queries that have at least one valid positive and one valid negative; 0 when there are none
    (still attached to the graph, so backward() works)."""
    d_pos = (query[:, None, :] - positives).pow(2).sum(-1)  # (B, P)
    d_neg = (query[:, None, :] - negatives).pow(2).sum(-1)  # (B, Q)
    has_pos = pos_mask.any(dim=1)
    has_neg = neg_mask.any(dim=1)
    best_pos = torch.where(pos_mask, d_pos, torch.full_like(d_pos, math.inf)).min(dim=1).values
    best_pos = torch.where(has_pos, best_pos, torch.zeros_like(best_pos))  # no inf reaches the arithmetic
    hinge = torch.relu(margin + best_pos[:, None] - d_neg)
    hinge = torch.where(neg_mask, hinge, torch.zeros_like(hinge))  # hinge >= 0: masked zeros never win max
    lazy = hinge.max(dim=1).values
    valid = (has_pos & has_neg).to(lazy.dtype)
    return (lazy * valid).sum() / valid.sum().clamp(min=1.0)


def make_optimizer(model: nn.Module, lr: float = 1e-4, weight_decay: float = 1e-7) -> torch.optim.Optimizer:
    """Adam with the paper's defaults."""
    return torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)


def save_checkpoint(path: Path, model: nn.Module, optimizer: torch.optim.Optimizer, meta: dict[str, Any]) -> Path:
    """Atomically write weights, optimizer state and a JSON-able meta dict to one torch file."""
    path = Path(path)
    state = {"model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
             "optimizer": optimizer.state_dict(), "network": network_spec(model), "meta": dict(meta)}
    atomic_write_bytes(path, lambda handle: torch.save(state, handle))
    return path


def load_checkpoint(path: Path, model: nn.Module, optimizer: torch.optim.Optimizer | None) -> dict[str, Any]:
    """Restore model (and optimizer, when given) from `save_checkpoint`; returns its meta dict.

    A missing, corrupt or mismatching file raises PipelineError naming the path."""
    path = Path(path)
    state = load_state(path, map_location="cpu")
    if not isinstance(state, dict) or not {"model", "optimizer", "meta"} <= set(state):
        raise PipelineError("not a training checkpoint (expected model, optimizer and meta)", where=path)
    load_into(model, state["model"], path)
    if optimizer is not None:
        try:  # torch moves the moments onto each parameter's device
            optimizer.load_state_dict(state["optimizer"])
        except Exception as exc:
            raise PipelineError(f"optimizer state does not match ({type(exc).__name__}: {exc})", where=path) from exc
    return dict(state["meta"])


def _frame_shape(modality: str, inputs: np.ndarray) -> None:
    if modality == "lidar":  # points (pointnetvlad) or polar images (polar)
        ok = (inputs.ndim == 3 and inputs.shape[2] == 3) or inputs.ndim == 4
        expected = "(N, P, 3) or (N, C, rings, sectors)"
    elif modality == "panorama":
        ok = inputs.ndim == 4 and inputs.shape[1] == 3
        expected = "(N, 3, H, W)"
    else:
        raise PipelineError(f"unknown modality {modality!r}", where="modality")
    if not ok:
        raise PipelineError(f"{modality} inputs must be {expected}, got {inputs.shape}", where="inputs")


def _check_csr(name: str, indptr: np.ndarray, indices: np.ndarray, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    indptr = np.asarray(indptr, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    if indptr.shape != (n_frames + 1,) or indptr[0] != 0 or indptr[-1] != len(indices) or np.any(np.diff(indptr) < 0):
        raise PipelineError(f"{name} CSR indptr must be non-decreasing, of length N+1 = {n_frames + 1}, "
                            f"from 0 to len(indices)", where=name)
    if len(indices) and (indices.min() < 0 or indices.max() >= n_frames):
        raise PipelineError(f"{name} CSR indices must lie in [0, {n_frames})", where=name)
    # Sorted within each row: a decrease is only allowed where a new row starts.
    drops = np.flatnonzero(np.diff(indices) < 0) + 1
    if len(drops) and not np.all(np.isin(drops, indptr)):
        raise PipelineError(f"{name} CSR indices must be sorted within each row", where=name)
    return indptr, indices


def _in_sorted(row: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Boolean mask: which candidates occur in the sorted array row."""
    if len(row) == 0:
        return np.zeros(len(candidates), dtype=bool)
    at = np.minimum(np.searchsorted(row, candidates), len(row) - 1)
    return row[at] == candidates


def _draw_negatives(frame: int, nonneg: np.ndarray, in_batch: np.ndarray, count: int, n_frames: int,
                    rng: np.random.Generator, hard: np.ndarray | None = None, hard_count: int = 0) -> np.ndarray:
    """Up to `count` distinct valid negatives of `frame`: up to `hard_count` from `hard` (its hard negatives,
    already valid), then in-batch frames, then random top-up."""
    first = np.zeros(0, np.int64)
    if hard is not None and hard_count > 0 and len(hard):
        first = rng.choice(hard, size=min(hard_count, len(hard)), replace=False).astype(np.int64)
    pool = in_batch[(in_batch != frame) & ~_in_sorted(nonneg, in_batch) & ~np.isin(in_batch, first)]
    if len(first) + len(pool) >= count:
        return np.concatenate([first, rng.choice(pool, size=count - len(first), replace=False)])
    chosen = list(first) + list(pool)
    excluded_self = 0 if _in_sorted(nonneg, np.array([frame]))[0] else 1
    available = n_frames - len(nonneg) - excluded_self  # every valid negative in the sequence
    target = min(count, available)
    taken = set(chosen)
    for _ in range(_REJECTION_ROUNDS):
        if len(chosen) >= target:
            break
        draws = rng.integers(0, n_frames, size=2 * (target - len(chosen)) + 4)
        draws = draws[(draws != frame) & ~_in_sorted(nonneg, draws)]
        for value in draws.tolist():
            if value not in taken:
                taken.add(value)
                chosen.append(value)
                if len(chosen) >= target:
                    break
    if len(chosen) < target:  # nearly every frame excluded: enumerate the few that are left
        rest = np.setdiff1d(np.arange(n_frames), np.concatenate([nonneg, [frame], np.array(chosen, np.int64)]))
        chosen.extend(rng.choice(rest, size=min(target - len(chosen), len(rest)), replace=False).tolist())
    return np.asarray(chosen, dtype=np.int64)


def _to_tensor(batch: np.ndarray, device: str) -> torch.Tensor:
    return torch.from_numpy(np.array(batch, dtype=np.float32)).to(device)  # a writable copy of the memmap rows


def _disc(rng: np.random.Generator, count: int, radius: float) -> torch.Tensor:
    """(count, 2) steps uniform over the disc of that radius."""
    way = rng.uniform(0.0, 2.0 * math.pi, size=count)
    step = radius * np.sqrt(rng.uniform(0.0, 1.0, size=count))
    return torch.from_numpy(np.stack([step * np.cos(way), step * np.sin(way)], 1).astype(np.float32))


def _augment(frames: torch.Tensor, modality: str, rng: np.random.Generator, backbone: str = "",
             bev_shift: float = 0.0, light: float = 0.0, polar_shift: tuple[float, float, float] | None = None
             ) -> torch.Tensor:
    count = frames.shape[0]
    if backbone == "bev":  # BEV images: a turn by any angle (the network is exact at quarter turns only), and a
        # step of up to bev_shift (fraction of the half-width) in any direction: the other lane of a road
        angle = torch.from_numpy(rng.uniform(0.0, 2.0 * math.pi, size=count).astype(np.float32))
        shift = _disc(rng, count, bev_shift)
        return turn_images(frames, angle.to(frames.device), shift.to(frames.device))
    if frames.ndim == 4 and modality == "lidar":  # polar images: a turn by any fraction of the sectors
        shift = torch.from_numpy(rng.uniform(0.0, frames.shape[-1], size=count).astype(np.float32))
        frames = roll_fraction(frames, shift.to(frames.device))
        if polar_shift is not None and polar_shift[0] > 0:  # and a step sideways: the other lane of a road
            frames = shift_polar(frames, _disc(rng, count, polar_shift[0]).to(frames.device), *polar_shift[1:])
        return frames
    if modality == "lidar":
        yaw = torch.from_numpy(rng.uniform(0.0, 2.0 * math.pi, size=count).astype(np.float32))
        return rotate_yaw(frames, yaw.to(frames.device))
    shift = torch.from_numpy(rng.integers(0, frames.shape[-1], size=count))
    frames = roll_azimuth(frames, shift.to(frames.device))
    # panoramas: another light and other clutter per frame, so a positive pair rarely shares them
    return augment_light(frames, rng, RGB_MEAN, RGB_STD, light) if light > 0 else frames


def _padded(rows: list[np.ndarray], width: int) -> tuple[np.ndarray, np.ndarray]:
    index = np.zeros((len(rows), width), dtype=np.int64)
    mask = np.zeros((len(rows), width), dtype=bool)
    for r, values in enumerate(rows):
        index[r, :len(values)] = values
        mask[r, :len(values)] = True
    return index, mask


def draw_positives(q: int, positives: tuple[np.ndarray, np.ndarray], preferred: tuple[np.ndarray, np.ndarray] | None,
                   k: int, rng: np.random.Generator) -> np.ndarray:
    """Up to k positives of query q (never q itself), from its preferred ones when it has any."""
    def row_of(csr: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        row = csr[1][csr[0][q]:csr[0][q + 1]]
        return row[row != q]

    row = row_of(preferred) if preferred is not None else np.zeros(0, np.int64)
    row = row if len(row) else row_of(positives)
    return rng.choice(row, size=k, replace=False) if len(row) > k else row


def train_epoch(model: nn.Module, optimizer: torch.optim.Optimizer, inputs: np.ndarray,
                pos_indptr: np.ndarray, pos_indices: np.ndarray, nonneg_indptr: np.ndarray,
                nonneg_indices: np.ndarray, *, modality: str, queries_per_batch: int, positives_per_query: int,
                negatives_per_query: int, margin: float, augment: bool, seed: int, device: str = "cpu",
                progress: Callable | None = None, bev_shift: float = 0.0, light: float = 0.0,
                polar_shift: tuple[float, float, float] | None = None,
                preferred: tuple[np.ndarray, np.ndarray] | None = None,
                hard_negatives: tuple[np.ndarray, np.ndarray] | None = None, hard_per_query: int = 0,
                passes: int = 1) -> dict[str, Any]:
    """`passes` passes over every frame that has a positive, as a query, each in a seeded random order.

    inputs (N, P, 3) lidar or (N, 3, H, W) panorama float32, possibly an np.memmap (read batch by batch).
    Positives of i: pos_indices[pos_indptr[i]:pos_indptr[i+1]]; nonneg likewise (temporal exclusion zone
    plus positives); a valid negative of i is any other frame not in nonneg(i). Per batch the unique frames
    are embedded in one forward and the tuples index that embedding. bev_shift: with augment, BEV images also
    step by up to this fraction of their half-width; polar_shift (metres, min_range, max_range of the rings):
    with augment, polar images also step by up to that many metres in a random direction. preferred (a CSR
    subset of the positives, e.g. the verified ones): a query that has any draws its positives from those
    alone, because the lazy triplet loss learns from the closest positive only, and a temporal neighbour
    drawn beside a revisit from the other lane is always the closer one. hard_negatives (CSR of valid negatives
    per frame, e.g. look-alike places): up to hard_per_query of a query's negatives are drawn from its row."""
    started = time.perf_counter()
    _frame_shape(modality, inputs)
    n_frames = int(inputs.shape[0])
    pos_indptr, pos_indices = _check_csr("positives", pos_indptr, pos_indices, n_frames)
    nonneg_indptr, nonneg_indices = _check_csr("non-negatives", nonneg_indptr, nonneg_indices, n_frames)
    if preferred is not None:
        preferred = _check_csr("preferred positives", *preferred, n_frames)
    if hard_negatives is not None:
        hard_negatives = _check_csr("hard negatives", *hard_negatives, n_frames)
    if min(queries_per_batch, positives_per_query, negatives_per_query) < 1:
        raise PipelineError("queries_per_batch, positives_per_query and negatives_per_query must be >= 1",
                            where="train")
    rng = np.random.default_rng(seed)
    model.to(device)
    model.train()

    # A query needs a positive other than itself (a self-loop in the labels is ignored).
    row_of_entry = np.repeat(np.arange(n_frames), np.diff(pos_indptr))
    self_loops = np.bincount(row_of_entry[pos_indices == row_of_entry], minlength=n_frames)
    queries = np.flatnonzero(np.diff(pos_indptr) - self_loops > 0)
    queries = np.concatenate([queries[rng.permutation(len(queries))] for _ in range(passes)])
    n_batches = -(-len(queries) // queries_per_batch)
    batch_ids = range(n_batches)
    if progress is not None:
        batch_ids = progress(batch_ids, total=n_batches, desc="train")

    losses: list[float] = []
    frames_embedded = 0
    for b in batch_ids:
        batch_queries = queries[b * queries_per_batch:(b + 1) * queries_per_batch]
        positives = []
        for q in batch_queries:
            positives.append(draw_positives(int(q), (pos_indptr, pos_indices), preferred, positives_per_query, rng))
        in_batch = np.unique(np.concatenate([batch_queries, *positives]))
        negatives = [_draw_negatives(int(q), nonneg_indices[nonneg_indptr[q]:nonneg_indptr[q + 1]], in_batch,
                                     negatives_per_query, n_frames, rng,
                                     None if hard_negatives is None else
                                     hard_negatives[1][hard_negatives[0][q]:hard_negatives[0][q + 1]],
                                     min(hard_per_query, negatives_per_query)) for q in batch_queries]
        unique = np.unique(np.concatenate([in_batch, *negatives]))  # sorted: memmap reads stay forward

        frames = _to_tensor(inputs[unique], device)
        if augment:
            frames = _augment(frames, modality, rng, backbone_of(model), bev_shift, light, polar_shift)
        embedding = model(frames)
        frames_embedded += len(unique)

        pos_index, pos_mask = _padded(positives, positives_per_query)
        neg_index, neg_mask = _padded(negatives, negatives_per_query)
        def as_row(frame_ids: np.ndarray) -> torch.Tensor:  # frame index -> row of this batch's embedding
            return torch.from_numpy(np.searchsorted(unique, frame_ids)).to(device)

        loss = lazy_triplet_loss(embedding[as_row(batch_queries)], embedding[as_row(pos_index)],
                                 embedding[as_row(neg_index)], margin,
                                 torch.from_numpy(pos_mask).to(device), torch.from_numpy(neg_mask).to(device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))

    seconds = time.perf_counter() - started
    return {"loss_mean": float(np.mean(losses)) if losses else 0.0,
            "loss_first_batch": losses[0] if losses else 0.0,
            "loss_last_batch": losses[-1] if losses else 0.0,
            "batches": len(losses), "queries": int(len(queries)), "frames_embedded": int(frames_embedded),
            "seconds": seconds, "frames_per_s": frames_embedded / seconds if seconds > 0 else 0.0}


def embed(model: nn.Module, inputs: np.ndarray, batch_size: int = 64, device: str = "cpu",
          progress: Callable | None = None) -> np.ndarray:
    """Descriptors (N, D) float32 of every frame, in eval mode, `batch_size` frames per forward."""
    return _embed(model, inputs, batch_size, device, progress, 0)[0]


def embed_with_spectra(model: nn.Module, inputs: np.ndarray, frequencies: int, batch_size: int = 64,
                       device: str = "cpu", progress: Callable | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Descriptors and, from the same forward pass, each frame's feature-map azimuth spectrum (aligned.py's
    re-ranker): (N, D) float32, (N, rows, frequencies) complex64, and the maps' width (columns around the
    azimuth). Cylinder networks only (they have `pool`)."""
    return _embed(model, inputs, batch_size, device, progress, frequencies)


@torch.no_grad()
def _embed(model: nn.Module, inputs: np.ndarray, batch_size: int, device: str, progress: Callable | None,
           frequencies: int) -> tuple[np.ndarray, np.ndarray | None, int]:
    from stages.retrieval.aligned import aligned_spectrum

    if batch_size < 1:
        raise PipelineError("batch_size must be >= 1", where="embed")
    n_frames = int(inputs.shape[0])
    was_training = model.training
    model.to(device)
    model.eval()
    descriptors = np.empty((n_frames, int(getattr(model, "out_dim", 0))), dtype=np.float32)
    spectra, width = None, 0
    starts = range(0, n_frames, batch_size)
    if progress is not None:
        starts = progress(starts, total=len(starts), desc="embed")
    try:
        for start in starts:
            stop = min(start + batch_size, n_frames)
            x = _to_tensor(inputs[start:stop], device)
            if frequencies:
                features = model.features(x)
                batch = model.pool(features).cpu().numpy()
                spectrum = aligned_spectrum(features.cpu().numpy(), frequencies)
                width = int(features.shape[-1])
                if spectra is None:
                    spectra = np.empty((n_frames, *spectrum.shape[1:]), dtype=np.complex64)
                spectra[start:stop] = spectrum
            else:
                batch = model(x).cpu().numpy()
            if descriptors.shape[1] != batch.shape[1]:  # a network without an out_dim attribute
                descriptors = np.empty((n_frames, batch.shape[1]), dtype=np.float32)
            descriptors[start:stop] = batch
    finally:
        model.train(was_training)
    return descriptors, spectra, width
