"""Describe: the training-free baselines' descriptors, in place of the train epochs.

`scancontext` reuses the Scan Contexts ingest computed for verification (ring keys + column-shift
re-ranking); `vlad` learns a vocabulary and a PCA on the sequence's own ORB features. The entry looks like a
train entry to expand, export and evaluate (descriptors.npy), plus what `load_descriptors` needs to rebuild
the baseline's distance."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from schemas.errors import PipelineError

VERSION = 1
SECTIONS = ()  # the plan passes only the chosen baseline's keys (see plan._baseline_slice)
SPACE_FILE = "space.json"
ALIGNED_SPECTRA = "aligned_spectra.npy"  # a learned cylinder network's feature spectra (train)


def load_descriptors(entry: Path):
    """What retrieval searches for a train or describe entry: a plain (N, D) array, or a DescriptorSpace
    when a shortlist is re-ranked (Scan Context's column shift; a learned cylinder network's aligned maps)."""
    from stages.retrieval.neighbours import DescriptorSpace

    descriptors = np.load(entry / "descriptors.npy")
    space_path = entry / SPACE_FILE
    if not space_path.is_file():
        return descriptors
    space = json.loads(space_path.read_text())
    if space["variant"] == "scancontext":
        from stages.retrieval.baselines import ShiftDistance

        grids = np.load(entry / "scan_context.npy")
        return DescriptorSpace(descriptors, rerank=ShiftDistance(grids), shortlist=space["shortlist"])
    if space["variant"] == "aligned":
        from stages.retrieval.aligned import AlignedFeatureDistance

        spectra = np.load(entry / ALIGNED_SPECTRA)
        return DescriptorSpace(descriptors, rerank=AlignedFeatureDistance(spectra, space["width"]),
                               shortlist=space["shortlist"])
    return descriptors


def _scan_context(frames_dir: Path, cfg: dict, out: Path) -> dict:
    from stages.retrieval.baselines import scan_context_keys

    grids = np.load(frames_dir / "scan_context.npy")
    np.save(out / "scan_context.npy", grids)
    np.save(out / "descriptors.npy", scan_context_keys(grids))
    return {"shortlist": cfg["sc_shortlist"], "rings": int(grids.shape[1]), "sectors": int(grids.shape[2])}


def _vlad(frames_dir: Path, cfg: dict, seed: int, out: Path, progress) -> dict:
    from stages.retrieval.baselines import learn_pca, learn_vocabulary, orb_bits, project, vlad

    offsets = np.load(frames_dir / "kp_offsets.npy")
    features = np.memmap(frames_dir / "kp_desc.u8", dtype=np.uint8, mode="r").reshape(-1, 32)
    n = len(offsets) - 1
    rng = np.random.default_rng(seed)
    total = int(offsets[-1])
    sample = np.sort(rng.choice(total, size=min(total, cfg["vlad_train_features"]), replace=False))
    clusters = cfg["vlad_clusters"]
    if len(sample) < clusters:
        raise PipelineError(f"the panoramas have {total} ORB features in all, too few for a vocabulary of "
                            f"{clusters} words (lower baseline.vlad_clusters)", where="baseline.vlad_clusters")
    vocabulary = learn_vocabulary(orb_bits(features[sample]), clusters, cfg["vlad_kmeans_iterations"], seed)

    def frame_vlad(i: int) -> np.ndarray:
        return vlad(orb_bits(features[offsets[i]:offsets[i + 1]]), vocabulary)

    # PCA from at most 4096 frames, then frames projected one chunk at a time: the raw VLADs
    # (clusters * 256 floats each) of a long sequence would not fit in memory together
    fit_rows = np.sort(rng.choice(n, size=min(n, 4096), replace=False))
    fitted = np.stack([frame_vlad(i) for i in fit_rows])
    mean, components = learn_pca(fitted, cfg["vlad_dim"])
    descriptors = np.full((n, components.shape[0]), np.nan, dtype=np.float32)
    descriptors[fit_rows] = project(fitted, mean, components)
    del fitted
    todo = np.setdiff1d(np.arange(n), fit_rows)
    chunks = range(0, len(todo), 256)
    for start in (progress(chunks, total=len(chunks), desc="vlad") if progress else chunks):
        rows = todo[start:start + 256]
        descriptors[rows] = project(np.stack([frame_vlad(i) for i in rows]), mean, components)
    np.save(out / "descriptors.npy", descriptors)
    np.save(out / "vocabulary.npy", vocabulary)
    np.savez(out / "pca.npz", mean=mean, components=components)
    return {"clusters": clusters, "dim": int(components.shape[0]), "vocabulary_features": int(len(sample))}


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    cfg = conf["baseline"]
    variant = conf["variant"]
    frames_dir = inputs["frames"]
    if variant == "scancontext":
        info = _scan_context(frames_dir, cfg, out)
    elif variant == "vlad":
        info = _vlad(frames_dir, cfg, conf["seed"], out, env.progress)
    else:
        raise PipelineError(f"variant '{variant}' is not a training-free baseline", where="run.variant")
    (out / SPACE_FILE).write_text(json.dumps({"variant": variant, **info}, indent=2))
    return {"variant": variant, **info}
