"""Merge: P_i(e) = P_i(e-1) U verified(e), symmetric; verified pairs leave the negatives; every decided
pair (accepted or rejected) joins the log so it is never checked again."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stages.learning.labels import DECISIONS_SCHEMA, csr_union, load_labels, save_labels

VERSION = 2  # 2: decisions carry the panoramas' parallax; columns a check does not record are null
SECTIONS: tuple[str, ...] = ()


def merge_sets(sets: dict, src: np.ndarray, dst: np.ndarray) -> dict:
    return {"temporal": sets["temporal"], "pos": csr_union(sets["pos"], src, dst),
            "nonneg": csr_union(sets["nonneg"], src, dst)}


def main(conf: dict, inputs: dict[str, Path], out: Path, env) -> dict:
    sets, decisions = load_labels(inputs["labels"])
    verified = pq.read_table(inputs["verified"] / "verified.parquet")
    accepted = verified.column("accepted").to_numpy(zero_copy_only=False)
    src = verified.column("src").to_numpy()[accepted]
    dst = verified.column("dst").to_numpy()[accepted]
    columns = {field.name: (verified.column(field.name) if field.name in verified.column_names
                            else pa.nulls(verified.num_rows, field.type)) for field in DECISIONS_SCHEMA}
    columns["epoch"] = pa.array(np.full(verified.num_rows, env.epoch, dtype=np.int32))
    new = pa.table(columns)
    merged = merge_sets(sets, src, dst)
    save_labels(out, merged, pa.concat_tables([decisions.cast(DECISIONS_SCHEMA), new.cast(DECISIONS_SCHEMA)]))
    return {"accepted": int(accepted.sum()), "decided_total": decisions.num_rows + verified.num_rows,
            "positive_pairs": int(len(merged["pos"][1]) // 2)}
