"""What a consecutive-scan link's reason says, for the stages that read calibrate's temporal_checks.parquet
without its matcher (the odometry's pose graph reads which steps were predicted): kept apart from
paircheck2d so that those stages do not depend on the pair checks' code."""
from __future__ import annotations

import numpy as np

PREDICTED_REASON = "predicted from the neighbouring links"  # paircheck2d.predict_links
BRIDGED_REASON = "bridged at constant velocity"  # paircheck2d.bridge_links
# What a link is as a step of the odometry (posegraph's noise by kind): measured, predicted, bridged
STEP_MEASURED, STEP_PREDICTED, STEP_BRIDGED = 0, 1, 2


def is_predicted(links) -> np.ndarray:
    """(L,) bool: the links of a temporal_checks table (pyarrow) that are a guess, not a measurement:
    predicted (predict_links) or bridged (bridge_links)."""
    return np.array([r.startswith((PREDICTED_REASON, BRIDGED_REASON)) for r in links.column("reason").to_pylist()],
                    dtype=bool)


def is_bridged(links) -> np.ndarray:
    """(L,) bool: the links of a temporal_checks table that bridge_links filled in (failed as registrations)."""
    return np.array([r.startswith(BRIDGED_REASON) for r in links.column("reason").to_pylist()], dtype=bool)


def step_kinds(links) -> np.ndarray:
    """(L,) int8: each link's kind as a step of the odometry (STEP_MEASURED / _PREDICTED / _BRIDGED)."""
    out = np.where(is_predicted(links), STEP_PREDICTED, STEP_MEASURED).astype(np.int8)
    out[is_bridged(links)] = STEP_BRIDGED
    return out
