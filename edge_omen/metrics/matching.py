"""Greedy matching by score on centre distance, the rule av2's forecasting and nuScenes' detection share.

Predictions are taken in a given global order (by detection score, descending; equal scores: later in
the input first, which is what `sorted((score, i) ...)[::-1]` does). Each takes the nearest GT of its own
frame that is still free (equal distances: the first in the frame's list) and matches it iff the distance
is below the threshold; a matched GT is taken.

`greedy_match` runs several configurations at once (a configuration = which GT may be matched, and a
threshold), vectorised over frames: step r handles the r-th prediction of every frame together, which is
exact because frames are independent.
"""

from __future__ import annotations

import numpy as np


def score_order(score: np.ndarray) -> np.ndarray:
    """Indices by score descending, ties broken by index descending (av2 / nuScenes order)."""
    return np.lexsort((np.arange(len(score)), score))[::-1]


def greedy_match(pred_frame: np.ndarray, pred_xy: np.ndarray, order: np.ndarray, gt_frame: np.ndarray,
                 gt_xy: np.ndarray, eligible: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Match predictions to GT for C configurations at once.

    pred_frame (P,), pred_xy (P, 2); order (P,): processing order (a permutation of 0..P-1);
    gt_frame (G,), gt_xy (G, 2); eligible (C, G) bool: the GT each configuration may match;
    thresholds (C,): match iff distance < threshold. Returns (C, P): the matched GT index or -1.
    """
    C = eligible.shape[0]
    P = len(pred_frame)
    match = np.full((C, P), -1, dtype=np.int64)
    if P == 0 or len(gt_frame) == 0:
        return match
    frames, pred_local = np.unique(pred_frame, return_inverse=True)
    # GT of those frames, padded per frame: (F, Gmax)
    gt_in = np.isin(gt_frame, frames)
    g_idx = np.flatnonzero(gt_in)
    if len(g_idx) == 0:
        return match
    g_local = np.searchsorted(frames, gt_frame[g_idx])
    sort = np.argsort(g_local, kind="stable")
    g_idx, g_local = g_idx[sort], g_local[sort]
    starts = np.searchsorted(g_local, np.arange(len(frames)))
    slot = np.arange(len(g_idx)) - starts[g_local]
    g_max = int(slot.max()) + 1
    pad_xy = np.full((len(frames), g_max, 2), np.inf)
    pad_xy[g_local, slot] = gt_xy[g_idx]
    pad_index = np.full((len(frames), g_max), -1, dtype=np.int64)
    pad_index[g_local, slot] = g_idx
    free = np.zeros((C, len(frames), g_max), dtype=bool)
    free[:, g_local, slot] = eligible[:, g_idx]
    # rank of each prediction within its frame, in processing order
    lf_in_order = pred_local[order]
    by_frame = np.argsort(lf_in_order, kind="stable")
    first = np.searchsorted(lf_in_order[by_frame], np.arange(len(frames)))
    rank = np.empty(P, dtype=np.int64)
    rank[by_frame] = np.arange(P) - first[lf_in_order[by_frame]]
    thr = np.asarray(thresholds, dtype=np.float64)[:, None]
    for r in range(int(rank.max()) + 1):
        at = order[rank == r]  # (n,) one prediction per frame
        lf = pred_local[at]
        diff = pad_xy[lf] - pred_xy[at][:, None, :]  # (n, Gmax, 2)
        d = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1])  # (n, Gmax), inf for padding
        avail = free[:, lf, :]  # (C, n, Gmax)
        dd = np.where(avail, d[None], np.inf)
        j = dd.argmin(axis=-1)  # (C, n)
        best = np.take_along_axis(dd, j[..., None], axis=-1)[..., 0]
        ok = best < thr
        cc, nn = np.nonzero(ok)
        free[cc, lf[nn], j[cc, nn]] = False
        match[cc, at[nn]] = pad_index[lf[nn], j[cc, nn]]
    return match
