"""Write docs/configuration.md from the typed config models (schemas/config.py).

    python docs/make_config_reference.py           # rewrite docs/configuration.md
    python docs/make_config_reference.py --check   # exit 1 when the file is stale

Every key's type, range, default and meaning come from the pydantic fields; the "a change reruns" column
is computed by planning a run with the default config and with that one key changed, and listing the
stage nodes whose cache key differs (so it can never drift from what the runner really does).
"""
from __future__ import annotations

import argparse
import sys
import typing
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # runnable as a plain script from any folder
    sys.path.insert(0, str(ROOT))

from pipeline.config import toml_value  # noqa: E402  (after the path setup above)

OUTPUT = ROOT / "docs" / "configuration.md"

# One paragraph per section; a test fails when a section has none.
SECTION_INTRO = {
    "run": "What to run and where: variant, epochs, seed, the executor for the parallel stages and the "
           "torch device. Only `seed` (train) and `variant` (evaluate) enter cache keys: moving a run from "
           "the local executor to a dask cluster, or from CPU to GPU, reuses its cache.",
    "ingest": "How frames are read and preprocessed once: which topics of a ROS bag (`topic`, `odom_topic`), "
              "which frames (`min_spacing`, `min_interval` thin a 10-20 Hz log with stops before anything else "
              "reads it; `min_spacing` acts on datasets that bring their own odometry (a ROS bag's nav_msgs/Odometry): "
              "0.5 m removes every standing frame of the KITTI 00/05 and CARMEN trajectories and keeps the "
              "median 5-frame window at 4.4-5.3 m, near the simulator's 1 m spacing the defaults were set on; "
              "see `bench/bench_spacing.py`; `min_turn` = 20 degrees keeps the frames of a turn on the spot that "
              "distance alone drops, which the chained 2D registrations need: on the three indoor CARMEN logs their ATE "
              "fell from 25-40 m to 2.4-8 m), network inputs (points per cloud, panorama size) "
              "and verification data (downsampled clouds with normals and Scan Contexts for LiDAR, ORB "
              "keypoints for panoramas). A change reruns the whole pipeline, except for `chunk_frames`.",
    "temporal": "The initial pseudo labels. With `source = \"temporal\"` positives of frame i are the frames "
                "with 0 < |i-j| <= window and negatives those with |i-j| > negative_factor * window (frames "
                "of another run are always negatives). `supervised` uses `ground_truth` radii instead. "
                "`negative_radius` must be >= `positive_radius`.",
    "net": "The descriptor network: for LiDAR and 2D laser a circular CNN on polar images (or a BEV CNN, or "
           "PointNetVLAD on points); for panoramas the same circular CNN; the circular CNNs pool by the azimuth "
           "spectrum (fourier) or NetVLAD.",
    "train": "One training epoch: lazy triplet loss over (query, positives, negatives) tuples, Adam.",
    "expand": "+F, first half: feature neighbours closer than the frame's temporal neighbours (tau_i) become "
              "candidates for verification.",
    "verify": "+F, second half: the geometric check of candidates (ICP for LiDAR, keypoints + RANSAC for "
              "panoramas) against a per-frame threshold eps_i computed from temporal neighbours.",
    "baseline": "The training-free baselines, `--variant scancontext` (LiDAR and 2D laser: ring keys searched "
                "with faiss, a shortlist re-ranked by the column-shift Scan Context distance) and `--variant "
                "vlad` (panoramas: VLAD over the ORB features ingest keeps, vocabulary and PCA learned on the "
                "sequence). They replace the train epochs with one describe stage; expand, verify, export and "
                "evaluate run as for the learned variants. Their *a change reruns* column is planned with that "
                "variant.",
    "consistency": "After the last merge (runs with expand enabled): the verified loop closures and the "
                   "odometry (the dataset's own, else the chained registrations of consecutive frames from "
                   "calibrate) in one GTSAM pose graph, solved robustly (GNC, optionally after PCM); planar "
                   "(Pose2) for 2D laser and panoramas, 6-DoF for 3D LiDAR; panorama closures constrain the "
                   "heading only. Closures it rejects keep their row in edges.parquet with `consistent = "
                   "false` and leave loop_closures.g2o and the DeepMapping2 arrays unless `keep_rejected`; "
                   "export writes poses_odometry / poses_optimized (KITTI .txt, TUM .tum). Measured in "
                   "`bench/bench_consistency.py`.",
    "export": "The SLAM-ready files in RUN/export (see docs/formats.md).",
    "evaluate": "Metrics against ground-truth poses (only when the dataset has them): recall@k, heading "
                "diversity, edge precision.",
}

MODALITY_FOR_PLANNING = "lidar"


# --------------------------------------------------------------------------- rendering of values
def type_name(annotation) -> str:
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return "one of " + ", ".join(toml_value(v) for v in typing.get_args(annotation))
    if origin is list:
        (item,) = typing.get_args(annotation)
        return f"list of {type_name(item)}"
    return {int: "integer", float: "float", bool: "boolean", str: "string"}.get(annotation, str(annotation))


def range_text(field) -> str:
    parts = []
    for rule in field.metadata:
        for attr, symbol in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
            if getattr(rule, attr, None) is not None:
                parts.append(f"{symbol} {getattr(rule, attr)}")
        if getattr(rule, "min_length", None) is not None:
            parts.append(f"length >= {rule.min_length}")
    return ", ".join(parts)


def cell(text: str) -> str:
    """Markdown table cells cannot hold a raw pipe."""
    return text.replace("|", "\\|")


# --------------------------------------------------------------------------- what a change reruns
def changed_value(section: str, key: str, field, default):
    """A valid value different from the default, as TOML text for --set (None if none is found)."""
    from pipeline.config import resolve_config
    from schemas.errors import ConfigError

    annotation = field.annotation
    if typing.get_origin(annotation) is typing.Literal:
        candidates = [v for v in typing.get_args(annotation) if v != default]
    elif annotation is bool:
        candidates = [not default]
    elif annotation is int:
        candidates = [default + 1, default * 2, default - 1]
    elif annotation is float:
        candidates = [default * 2, default / 2, default + 1.0, 1.0, 0.5]
    elif typing.get_origin(annotation) is list:
        candidates = [list(default) + list(default[-1:])]
    elif annotation is str:
        candidates = ["tcp://127.0.0.1:8786"]
    else:
        candidates = []
    for value in candidates:
        if value == default:  # e.g. 0.0 * 2
            continue
        text = toml_value(value)
        try:
            resolve_config(overrides=[f"{section}.{key}={text}"])
        except ConfigError:
            continue
        return text
    return None


def plan_keys(conf) -> dict[str, str]:
    from pipeline.plan import build_plan
    from pipeline.runner import compute_keys

    return compute_keys(build_plan(conf, [], MODALITY_FOR_PLANNING, has_poses=True))


def compress_nodes(node_ids: list[str]) -> str:
    """['train@1', 'train@2', 'export'] -> 'train@1-2, export' (order of the plan kept)."""
    grouped: dict[str, list[int]] = {}
    for node_id in node_ids:
        stage, _, epoch = node_id.partition("@")
        grouped.setdefault(stage, [])
        if epoch:
            grouped[stage].append(int(epoch))
    parts = []
    for stage, epochs in grouped.items():
        if not epochs:
            parts.append(stage)
        elif len(epochs) == 1:
            parts.append(f"{stage}@{epochs[0]}")
        elif epochs == list(range(epochs[0], epochs[-1] + 1)):
            parts.append(f"{stage}@{epochs[0]}-{epochs[-1]}")
        else:
            parts.append(f"{stage}@" + ",".join(map(str, epochs)))
    return ", ".join(parts)


def planning_variant(section: str, key: str) -> str | None:
    """The baseline keys only matter to their own variant: plan those with it."""
    from schemas.config import BASELINE_KEY_PREFIX

    if section != "baseline":
        return None
    return next(variant for variant, prefix in BASELINE_KEY_PREFIX.items() if key.startswith(prefix))


def reruns_for(section: str, key: str, field, default, baseline: dict[str, str]) -> str:
    from pipeline.config import resolve_config

    text = changed_value(section, key, field, default)
    if text is None:
        return "?"
    variant = planning_variant(section, key)
    if variant is not None:
        baseline = plan_keys(resolve_config(variant=variant))
    keys = plan_keys(resolve_config(variant=variant, overrides=[f"{section}.{key}={text}"]))
    changed = [node for node, k in keys.items() if baseline.get(node) != k]
    if not changed:
        return "nothing (not in a cache key)"
    if set(changed) >= set(baseline):
        return "everything"
    return compress_nodes(changed)


# --------------------------------------------------------------------------- the document
def render() -> str:
    from pipeline.config import resolve_config
    from schemas.config import VARIANT_PRESETS, PipelineConfig

    defaults = PipelineConfig()
    baseline = plan_keys(resolve_config())
    out = [
        "# Configuration reference",
        "",
        "<!-- Generated by docs/make_config_reference.py from schemas/config.py; do not edit by hand. "
        "Regenerate: python docs/make_config_reference.py -->",
        "",
        "Every parameter of `tfvpr-pipeline run`, grouped by section as in `pipeline.toml` "
        "(`tfvpr-pipeline config` prints the defaults as TOML).",
        "",
        "## How settings combine",
        "",
        "Later sources win:",
        "",
        "1. the defaults below;",
        "2. the preset of the chosen variant (table below; the variant comes from `--variant`, else `run.variant`);",
        "3. `--config FILE` (a TOML file with the same sections; unknown keys are errors that name the nearest "
        "valid key);",
        "4. `--set section.key=value` (repeatable; the value is read as TOML, else as a plain string);",
        "5. the dedicated flags `--variant`, `--epochs`, `--seed`, `--executor`, `--scheduler`.",
        "",
        "A preset only changes defaults: the keys it sets (" + ", ".join(
            f"`{k}`" for k in preset_keys(VARIANT_PRESETS)) + ") can still be set in a config file or with "
        "`--set`, for example `--variant tfvpr --set train.augment=false`.",
        "",
        "The resolved configuration of a run is saved as `RUN/config.toml` and in `RUN/run.json`.",
        "",
        "The column *a change reruns* lists the stage nodes whose cache key changes when only that key "
        "changes (computed from the default plan: " + f"{defaults.run.epochs} epochs, variant "
        f"`{defaults.run.variant}`, a dataset with poses; `@e` = epoch e). Everything else is reused.",
        "",
        "## Variant presets",
        "",
    ]
    out += presets_table(VARIANT_PRESETS)
    for section_name, section_field in PipelineConfig.model_fields.items():
        section_model = section_field.annotation
        section_defaults = getattr(defaults, section_name)
        out += ["", f"## [{section_name}]", "", SECTION_INTRO.get(section_name, ""), "",
                "| key | type | range | default | meaning | a change reruns |",
                "|---|---|---|---|---|---|"]
        for key, field in section_model.model_fields.items():
            default = getattr(section_defaults, key)
            out.append("| " + " | ".join(cell(c) for c in (
                f"`{key}`", type_name(field.annotation), range_text(field), f"`{toml_value(default)}`",
                field.description or "", reruns_for(section_name, key, field, default, baseline))) + " |")
    return "\n".join(out) + "\n"


def preset_keys(presets: dict) -> list[str]:
    keys: list[str] = []
    for preset in presets.values():
        for section, values in preset.items():
            for key in values:
                if f"{section}.{key}" not in keys:
                    keys.append(f"{section}.{key}")
    return keys


def presets_table(presets: dict) -> list[str]:
    keys = preset_keys(presets)
    lines = ["| variant | " + " | ".join(f"`{k}`" for k in keys) + " |",
             "|---|" + "---|" * len(keys)]
    for name, preset in presets.items():
        values = []
        for dotted in keys:
            section, key = dotted.split(".")
            value = preset.get(section, {}).get(key)
            values.append("" if value is None else f"`{toml_value(value)}`")
        lines.append(f"| `{name}` | " + " | ".join(values) + " |")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/configuration.md is stale")
    parser.add_argument("--out", type=Path, default=OUTPUT, help="where to write (default: docs/configuration.md)")
    args = parser.parse_args()
    text = render()
    if args.check:
        current = args.out.read_text(encoding="utf-8") if args.out.is_file() else ""
        if current != text:
            print(f"{args.out} is stale: run python docs/make_config_reference.py", file=sys.stderr)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
