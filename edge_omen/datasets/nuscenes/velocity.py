"""Box velocities as the devkit computes them (`NuScenes.box_velocity`), on the tables.

nuScenes stores no velocities: the devkit differences an instance's positions over its neighbouring
annotations (`prev` / `next`): centred when both exist, one-sided at a track's ends, and "unknown"
(nan) for a single annotation or when the neighbours are more than 1.5 s apart (3 s when centred).
The devkit evaluates against exactly these, so the import uses the same rule; tests/datasets checks
it value for value against the devkit.
"""

from __future__ import annotations

import numpy as np

from .tables import Tables

MAX_TIME_DIFF_S = 1.5


def box_velocity(tables: Tables, annotation_token: str, max_time_diff_s: float = MAX_TIME_DIFF_S) -> np.ndarray:
    """(vx, vy, vz) in the global frame, m/s; nan where the devkit gives nan."""
    current = tables.get("sample_annotation", annotation_token)
    has_prev, has_next = current["prev"] != "", current["next"] != ""
    if not has_prev and not has_next:
        return np.full(3, np.nan)
    first = tables.get("sample_annotation", current["prev"], f"sample_annotation {annotation_token}") if has_prev \
        else current
    last = tables.get("sample_annotation", current["next"], f"sample_annotation {annotation_token}") if has_next \
        else current
    pos_diff = np.asarray(last["translation"], dtype=np.float64) - np.asarray(first["translation"], dtype=np.float64)
    time_last = 1e-6 * tables.sample(last["sample_token"])["timestamp"]
    time_first = 1e-6 * tables.sample(first["sample_token"])["timestamp"]
    time_diff = time_last - time_first
    if has_next and has_prev:
        max_time_diff_s *= 2  # a centred difference may span twice as long
    if time_diff > max_time_diff_s:
        return np.full(3, np.nan)
    return pos_diff / time_diff
