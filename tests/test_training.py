"""Lazy triplet loss, tuple sampling, the training epoch, embedding and resumable checkpoints."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from schemas.errors import PipelineError
from stages.learning.nets import build_network
from stages.learning.training import (_draw_negatives, draw_positives, embed, lazy_triplet_loss, load_checkpoint, make_optimizer,
                             save_checkpoint, train_epoch)


def band_csr(n_frames: int, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Sorted CSR of { j : 0 < |i-j| <= radius } (what the temporal stage produces)."""
    indptr, indices = [0], []
    for i in range(n_frames):
        indices += [j for j in range(max(0, i - radius), min(n_frames, i + radius + 1)) if j != i]
        indptr.append(len(indices))
    return np.asarray(indptr, np.int64), np.asarray(indices, np.int64)


def corridor_clouds(n_frames: int, points: int, seed: int = 0) -> np.ndarray:
    """(N, P, 3) float32: a sensor driving along x through distinct objects; neighbours in time overlap."""
    rng = np.random.default_rng(seed)
    objects = []
    for centre_x in np.arange(-4.0, 0.5 * n_frames + 4.0, 2.0):
        kind = rng.integers(3)
        size = rng.uniform(0.3, 1.5, 3)
        blob = rng.normal(size=(80, 3)) * size if kind == 0 else rng.uniform(-size, size, (80, 3))
        if kind == 2:  # a wall segment
            blob[:, 1] *= 0.05
        objects.append(blob + [centre_x, rng.uniform(-4, 4), 0.0])
    world = np.concatenate(objects)
    clouds = np.empty((n_frames, points, 3), np.float32)
    for i in range(n_frames):
        local = world - [0.5 * i, 0.0, 0.0]
        near = np.flatnonzero(np.linalg.norm(local[:, :2], axis=1) < 6.0)
        clouds[i] = local[rng.choice(near, points, replace=len(near) < points)] / 6.0
    return clouds


def small_model(modality: str = "lidar", seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_network(modality, (16, 32) if modality == "lidar" else (8, 16), clusters=4, out_dim=16)


EPOCH = dict(queries_per_batch=8, positives_per_query=2, negatives_per_query=4, margin=0.2)


def epoch_args(n_frames: int, window: int = 2):
    return (*band_csr(n_frames, window), *band_csr(n_frames, 2 * window))


def full_lazy_loss(model, inputs, window: int = 2) -> float:
    """Loss of every query with all its positives and all its valid negatives, on eval-mode descriptors."""
    d = torch.from_numpy(embed(model, inputs))
    n = len(d)
    frames = torch.arange(n)
    gap = (frames[:, None] - frames[None]).abs()
    pos_mask, neg_mask = (gap > 0) & (gap <= window), gap > 2 * window
    everyone = d[None].expand(n, n, -1)
    return float(lazy_triplet_loss(d, everyone, everyone, 0.2, pos_mask, neg_mask))


# --- the loss ----------------------------------------------------------------------------------------------

def test_loss_is_zero_when_every_triplet_satisfies_the_margin():
    query = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    positives = query[:, None, :] + 0.01
    negatives = -query[:, None, :].repeat(1, 3, 1)  # squared distance 4 >> margin
    masks = torch.ones(2, 1, dtype=torch.bool), torch.ones(2, 3, dtype=torch.bool)
    assert float(lazy_triplet_loss(query, positives, negatives, 0.5, *masks)) == 0.0


def test_loss_takes_best_positive_and_hardest_negative():
    query = torch.zeros(1, 1)
    positives = torch.tensor([[[1.0], [0.5]]])  # squared distances 1, 0.25: best = 0.25
    negatives = torch.tensor([[[0.6], [2.0], [0.7]]])  # 0.36, 4, 0.49: hardest = 0.36
    loss = lazy_triplet_loss(query, positives, negatives, 0.3, torch.ones(1, 2, dtype=torch.bool),
                             torch.ones(1, 3, dtype=torch.bool))
    assert float(loss) == pytest.approx(0.3 + 0.25 - 0.36)


def test_loss_masks_entries_and_queries():
    query = torch.zeros(3, 1)
    positives = torch.tensor([[[0.0], [5.0]], [[0.0], [0.0]], [[1.0], [1.0]]])
    negatives = torch.tensor([[[0.1], [0.0]], [[0.0], [0.0]], [[0.0], [0.0]]])
    pos_mask = torch.tensor([[False, True], [True, True], [True, True]])  # query 0: only the far positive
    neg_mask = torch.tensor([[True, False], [False, False], [True, True]])  # query 1: no valid negative
    loss = lazy_triplet_loss(query, positives, negatives, 0.2, pos_mask, neg_mask)
    expected = ((0.2 + 25.0 - 0.01) + (0.2 + 1.0 - 0.0)) / 2  # query 1 leaves the mean
    assert float(loss) == pytest.approx(expected)


def test_loss_without_valid_tuples_is_zero_and_differentiable():
    query = torch.randn(2, 4, requires_grad=True)
    loss = lazy_triplet_loss(query, torch.randn(2, 3, 4), torch.randn(2, 5, 4), 0.2,
                             torch.zeros(2, 3, dtype=torch.bool), torch.ones(2, 5, dtype=torch.bool))
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.equal(query.grad, torch.zeros_like(query))


def test_loss_gradients_stay_finite_with_partial_masks():
    query = torch.randn(4, 8, requires_grad=True)
    pos_mask = torch.tensor([[True, False], [False, False], [True, True], [False, True]])
    loss = lazy_triplet_loss(query, torch.randn(4, 2, 8), torch.randn(4, 3, 8), 1.0, pos_mask,
                             torch.ones(4, 3, dtype=torch.bool))
    loss.backward()
    assert torch.isfinite(query.grad).all() and float(loss.detach()) > 0


# --- negative sampling ----------------------------------------------------------------------------------------

def test_negatives_are_valid_distinct_and_prefer_the_batch():
    rng = np.random.default_rng(0)
    nonneg = np.array([8, 9, 11, 12])
    in_batch = np.array([3, 8, 10, 40, 41])
    for count in (2, 6):
        negatives = _draw_negatives(10, nonneg, in_batch, count, 100, rng)
        assert len(negatives) == count == len(set(negatives.tolist()))
        assert not set(negatives.tolist()) & {8, 9, 10, 11, 12}
        in_pool = set(negatives.tolist()) & {3, 40, 41}
        assert len(in_pool) == min(count, 3)  # every valid in-batch frame is used before any random one


def test_negatives_when_few_frames_are_valid():
    rng = np.random.default_rng(1)
    nonneg = np.array([0, 1, 3, 4, 5, 6])  # of 8 frames, only 7 is a valid negative of frame 2
    assert _draw_negatives(2, nonneg, np.array([1, 2, 3]), 4, 8, rng).tolist() == [7]
    assert _draw_negatives(2, np.array([0, 1, 3, 4, 5, 6, 7]), np.array([2]), 4, 8, rng).tolist() == []


def test_hard_negatives_come_first_and_the_rest_as_before():
    nonneg = np.array([8, 9, 11, 12])
    in_batch = np.array([3, 8, 10, 40, 41])
    hard = np.array([60, 70, 80])
    negatives = _draw_negatives(10, nonneg, in_batch, 4, 100, np.random.default_rng(0), hard, 2)
    assert len(negatives) == 4 == len(set(negatives.tolist()))
    assert len(set(negatives[:2].tolist()) & {60, 70, 80}) == 2 and set(negatives[2:].tolist()) <= {3, 40, 41}
    # no hard negatives: the same draws as without the argument
    assert (_draw_negatives(10, nonneg, in_batch, 2, 100, np.random.default_rng(3), hard, 0)
            == _draw_negatives(10, nonneg, in_batch, 2, 100, np.random.default_rng(3))).all()


def test_look_alikes_never_include_a_place_the_frame_is_known_to_show(tmp_path):
    from stages.learning.labels import pairs_to_csr, window_csr
    from stages.train import hard_negative_sets
    import pyarrow as pa

    n = 40
    temporal = window_csr(np.zeros(n, np.int64), 1)
    pos = pairs_to_csr(n, np.r_[0, 0, 1], np.r_[20, 1, 2])  # frame 0 revisited at 20
    sets = {"temporal": temporal, "pos": pos, "nonneg": window_csr(np.zeros(n, np.int64), 2)}
    # the previous epoch's descriptors: 0 looks like 19-21 (the same place) and like 30 (another one)
    descriptors = np.zeros((n, 2), np.float32)
    descriptors[:, 0] = np.arange(n)
    # and 1 looks like 20: 1 is next to 20's positive 0, though 20 is nothing to 1 (the pair must stay out)
    descriptors[[1, 19, 20, 21, 30]] = [[0.0, 0.12], [0.05, 0.0], [0.0, 0.1], [0.1, 0.1], [0.2, 0.0]]
    folder = tmp_path
    np.save(folder / "descriptors.npy", descriptors)
    cfg = {"hard_negatives": 2, "hard_negative_source": "descriptors", "hard_negative_pool": 3}
    hard = hard_negative_sets(cfg, sets, None, folder, n)
    row = hard[1][hard[0][0]:hard[0][1]].tolist()
    assert 30 in row and not set(row) & {1, 2, 19, 20, 21}
    assert not set(hard[1][hard[0][20]:hard[0][21]].tolist()) & {0, 1, 18, 19, 21, 22}
    decisions = pa.table({"src": [0, 0, 5], "dst": [21, 30, 6], "accepted": [False, False, True]})
    cfg["hard_negative_source"] = "rejected"
    hard = hard_negative_sets(cfg, sets, decisions, folder, n)
    assert hard[1][hard[0][0]:hard[0][1]].tolist() == [30] and hard[1][hard[0][5]:hard[0][6]].tolist() == []
    assert hard_negative_sets(cfg, sets, decisions, None, n) is None  # the first epoch: no previous one


# --- the epoch -------------------------------------------------------------------------------------------------

def test_training_lowers_the_loss():
    inputs = corridor_clouds(48, 64)
    model = small_model()
    optimizer = make_optimizer(model, lr=3e-3)
    before = full_lazy_loss(model, inputs)
    for epoch in range(6):
        stats = train_epoch(model, optimizer, inputs, *epoch_args(48), modality="lidar", augment=False,
                            seed=epoch, **EPOCH)
    after = full_lazy_loss(model, inputs)
    assert stats["batches"] == 6 and stats["queries"] == 48
    assert after < 0.75 * before, (before, after)


def test_passes_visit_every_query_once_per_pass_and_hard_negatives_train():
    inputs = corridor_clouds(48, 64)
    model = small_model()
    optimizer = make_optimizer(model, lr=3e-3)
    # two far frames per query as its look-alikes (rows sorted, as CSR rows are)
    hard = (np.arange(49, dtype=np.int64) * 2,
            np.sort([[(i + 20) % 48, (i + 28) % 48] for i in range(48)], axis=1).ravel().astype(np.int64))
    stats = train_epoch(model, optimizer, inputs, *epoch_args(48), modality="lidar", augment=False, seed=0,
                        passes=2, hard_negatives=hard, hard_per_query=1, **EPOCH)
    assert stats["batches"] == 12 and stats["queries"] == 96 and np.isfinite(stats["loss_mean"])


def test_training_cannot_collapse_descriptors_onto_one_point():
    # Unlearnable input: the cheapest way down for a lazy triplet loss would be to shrink every descriptor onto
    # one point (loss = margin). The descriptor BatchNorm must keep them apart (without it: ~0.007 here).
    inputs = np.random.default_rng(0).normal(size=(32, 64, 3)).astype(np.float32) * 0.5
    model = small_model()
    optimizer = make_optimizer(model, lr=1e-3)
    for epoch in range(4):
        train_epoch(model, optimizer, inputs, *epoch_args(32), modality="lidar", augment=False, seed=epoch,
                    **EPOCH)
    d = embed(model, inputs)
    mean_sq_distance = ((d[:, None] - d[None]) ** 2).sum(-1).sum() / (32 * 31)
    assert mean_sq_distance > 0.05


def test_epoch_stats_and_batch_contents():
    inputs = corridor_clouds(30, 32)
    pos_indptr, pos_indices = band_csr(30, 2)
    pos_indptr[1:] -= 1  # frame 0's only "positive" is itself: it is no query
    pos_indices = pos_indices[1:]
    pos_indices[0] = 0
    seen = []

    def progress(iterable, total, desc):
        seen.append((total, desc))
        return iterable

    model = small_model()
    stats = train_epoch(model, make_optimizer(model), inputs, pos_indptr, pos_indices, *band_csr(30, 4),
                        modality="lidar", augment=True, seed=0, progress=progress, **EPOCH)
    assert set(stats) == {"loss_mean", "loss_first_batch", "loss_last_batch", "batches", "queries",
                          "frames_embedded", "seconds", "frames_per_s"}
    assert stats["queries"] == 29 and stats["batches"] == 4 and seen == [(4, "train")]
    # one forward per batch over unique frames: at most query + 2 positives + 4 negatives per query
    assert 29 * 3 // 2 <= stats["frames_embedded"] <= 29 * 7
    assert stats["loss_mean"] > 0 and stats["frames_per_s"] > 0


def test_epoch_is_deterministic_for_a_seed_and_reads_memmaps(tmp_path):
    inputs = corridor_clouds(24, 32)
    stored = np.lib.format.open_memmap(tmp_path / "frames.npy", mode="w+", dtype=np.float32, shape=inputs.shape)
    stored[:] = inputs
    stored.flush()
    weights = []
    for frames, seed in ((inputs, 5), (np.load(tmp_path / "frames.npy", mmap_mode="r"), 5), (inputs, 6)):
        model = small_model()
        train_epoch(model, make_optimizer(model), frames, *epoch_args(24), modality="lidar", augment=True,
                    seed=seed, **EPOCH)
        weights.append(model.state_dict())
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    assert not all(torch.equal(weights[0][k], weights[2][k]) for k in weights[0])


def test_panorama_epoch_with_roll_augmentation_runs_and_learns_something():
    rng = np.random.default_rng(0)
    strip = rng.normal(size=(3, 16, 160)).astype(np.float32)  # a long world, each frame a window of it
    inputs = np.stack([np.roll(strip[:, :, 4 * i:4 * i + 64], int(rng.integers(64)), axis=2) for i in range(24)])
    model = small_model("panorama")
    optimizer = make_optimizer(model, lr=3e-3)
    before = full_lazy_loss(model, inputs)
    for epoch in range(4):
        stats = train_epoch(model, optimizer, inputs, *epoch_args(24), modality="panorama", augment=True,
                            seed=epoch, **EPOCH)
    assert stats["queries"] == 24 and np.isfinite(stats["loss_mean"])
    assert full_lazy_loss(model, inputs) < before


def test_resumed_epoch_equals_uninterrupted_run(tmp_path):
    inputs = corridor_clouds(24, 32)
    args = epoch_args(24)
    model = small_model()
    optimizer = make_optimizer(model, lr=1e-3)
    train_epoch(model, optimizer, inputs, *args, modality="lidar", augment=True, seed=0, **EPOCH)
    save_checkpoint(tmp_path / "epoch0.pt", model, optimizer, {"epoch": 0, "seed": 0})
    train_epoch(model, optimizer, inputs, *args, modality="lidar", augment=True, seed=1, **EPOCH)

    resumed = small_model(seed=99)  # a different init: everything must come from the checkpoint
    resumed_optimizer = make_optimizer(resumed, lr=1e-3)
    assert load_checkpoint(tmp_path / "epoch0.pt", resumed, resumed_optimizer) == {"epoch": 0, "seed": 0}
    train_epoch(resumed, resumed_optimizer, inputs, *args, modality="lidar", augment=True, seed=1, **EPOCH)
    uninterrupted, again = model.state_dict(), resumed.state_dict()
    assert all(torch.equal(uninterrupted[k], again[k]) for k in uninterrupted)


def test_corrupt_missing_or_foreign_checkpoint_raises_pipeline_error(tmp_path):
    model = small_model()
    optimizer = make_optimizer(model)
    path = save_checkpoint(tmp_path / "ckpt.pt", model, optimizer, {"epoch": 1})
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(PipelineError) as corrupt:
        load_checkpoint(path, model, optimizer)
    assert corrupt.value.where == str(path)
    with pytest.raises(PipelineError):
        load_checkpoint(tmp_path / "absent.pt", model, optimizer)
    torch.manual_seed(0)
    other = build_network("lidar", (8,), 4, 16)
    save_checkpoint(tmp_path / "other.pt", other, make_optimizer(other), {})
    with pytest.raises(PipelineError, match="do not match"):
        load_checkpoint(tmp_path / "other.pt", model, optimizer)


def test_bad_inputs_raise_pipeline_error():
    model = small_model()
    optimizer = make_optimizer(model)
    inputs = corridor_clouds(10, 16)
    with pytest.raises(PipelineError, match="inputs"):
        train_epoch(model, optimizer, inputs[:, :, :2], *epoch_args(10), modality="lidar", augment=False,
                    seed=0, **EPOCH)
    pos_indptr, pos_indices = band_csr(10, 2)
    with pytest.raises(PipelineError, match="positives"):
        train_epoch(model, optimizer, inputs, pos_indptr[:-1], pos_indices, *band_csr(10, 4), modality="lidar",
                    augment=False, seed=0, **EPOCH)
    with pytest.raises(PipelineError, match="sorted"):
        train_epoch(model, optimizer, inputs, pos_indptr, pos_indices[::-1].copy(), *band_csr(10, 4),
                    modality="lidar", augment=False, seed=0, **EPOCH)


# --- embedding -------------------------------------------------------------------------------------------------

def test_embed_is_batched_eval_and_restores_mode():
    inputs = corridor_clouds(10, 32)
    model = small_model()
    model.train()
    whole = embed(model, inputs, batch_size=64)
    pieces = embed(model, inputs, batch_size=3)
    assert whole.shape == (10, 16) and whole.dtype == np.float32 and model.training
    np.testing.assert_allclose(pieces, whole, atol=1e-5)  # eval mode: no batch statistics
    np.testing.assert_allclose(np.linalg.norm(whole, axis=1), 1.0, atol=1e-5)


def test_verified_positives_are_drawn_first_when_a_query_has_them():
    from stages.learning.labels import csr_minus, csr_union, window_csr

    n = 30
    temporal = window_csr(np.zeros(n, np.int64), 2)
    positives = csr_union(temporal, np.array([5, 5]), np.array([25, 26]))  # two verified revisits of frame 5
    preferred = csr_minus(positives, temporal)
    assert preferred[1][preferred[0][5]:preferred[0][6]].tolist() == [25, 26]
    rng = np.random.default_rng(0)
    for _ in range(20):  # frame 5: only its two verified revisits; frame 12 (none verified): its temporal ones
        assert sorted(draw_positives(5, positives, preferred, 2, rng).tolist()) == [25, 26]
        drawn = draw_positives(12, positives, preferred, 2, rng)
        assert len(drawn) == 2 and set(drawn.tolist()) <= {10, 11, 13, 14}
    # without a preference, temporal and verified positives alike
    seen = set()
    for _ in range(50):
        seen |= set(draw_positives(5, positives, None, 2, rng).tolist())
    assert seen == {3, 4, 6, 7, 25, 26}

