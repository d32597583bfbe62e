"""How well the filter separates true from false proposals, against simulated ground truth.

A proposal is a true positive when it takes a ground-truth object of its class (every object the
simulator knows, labelled or not, occluded or not) within `match_m` metres of its centre, proposals
visiting in descending score, each object taken at most once; otherwise (a phantom, or a second
proposal for an object already taken) it is a false positive. With the label set's weights:
    fp_zeroed = false positives the filter gave weight 0 / false positives
    tp_kept   = true positives with weight 1 / true positives
both over all proposals and over the *tested* ones only (a track's first keyframe as a proposal; later
ones skip the test, method.md §2). `recall` (all proposals only) is the share of the class's ground-truth
objects within `range_m` of the ego that some proposal took: the old-class labels the step trains on at
all, whatever the filter says.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..errors import BadInput
from ..sequence.reader import SequenceReader
from ..store.labels import LabelSet

MATCH_M = 2.0  # the detection metrics' middle threshold (0.5 / 1 / 2 / 4 m)


def greedy_match(found: Sequence[tuple[str, float, float, float]], truth: Sequence[tuple[str, float, float]],
                 match_m: float = MATCH_M) -> list[int]:
    """found (label, x, y, score), truth (label, x, y) -> per found item, the index of the object it took
    (-1: none): greedy by descending score, each item the nearest free object of its class within match_m."""
    taken = [False] * len(truth)
    out = [-1] * len(found)
    for i in sorted(range(len(found)), key=lambda i: -found[i][3]):
        label, x, y, _ = found[i]
        best, best_d = -1, match_m
        for j, (g_label, gx, gy) in enumerate(truth):
            if taken[j] or g_label != label:
                continue
            d = math.hypot(gx - x, gy - y)
            if d < best_d:
                best, best_d = j, d
        if best >= 0:
            taken[best] = True
            out[i] = best
    return out


def _within(center: Any, range_m: float | None) -> bool:
    return range_m is None or math.hypot(center[0], center[1]) <= range_m


def filter_quality(sequences: dict[Path, LabelSet], match_m: float = MATCH_M,
                   range_m: float | None = None) -> dict[str, Any]:
    """Per class and over all: counts and the two shares, for label sets of simulated sequences."""
    counts: dict[str, Counter[str]] = {}
    truth: Counter[str] = Counter()  # ground-truth objects per class within range_m
    for path, ls in sequences.items():
        seen: set[int] = set()
        for kf in SequenceReader(path).keyframes(with_images=False):
            labels = list(ls.keyframes.get(kf.timestamp_ns, ()))
            if kf.gt_boxes is None:
                raise BadInput(f"{path} has no ground truth (simulated sequences only)")
            tp = [j >= 0 for j in greedy_match([(lab.box.label, lab.box.center[0], lab.box.center[1], lab.score or 0.0) for lab in labels],
                                              [(g.label, g.center[0], g.center[1]) for g in kf.gt_boxes], match_m)]
            truth.update(g.label for g in kf.gt_boxes if _within(g.center, range_m))
            for lab, is_tp in zip(labels, tp):
                c = counts.setdefault(lab.box.label, Counter())
                kept = lab.box.weight > 0
                tested = lab.box.track_id not in seen
                for scope in ("all", "tested") if tested else ("all",):
                    c[f"{scope}_{'tp' if is_tp else 'fp'}"] += 1
                    c[f"{scope}_{'tp_kept' if is_tp else 'fp_kept'}"] += kept
                if is_tp and _within(lab.box.center, range_m):
                    c["tp_in_range"] += 1
            seen |= {lab.box.track_id for lab in labels}
    total: Counter[str] = Counter()
    for k, c in counts.items():
        c["ground_truth"] = truth[k]
        total.update(c)
    return {"match_m": match_m, "range_m": range_m, "classes": {k: _shares(v) for k, v in sorted(counts.items())},
            "all": _shares(total)}


def _shares(c: Counter[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for scope in ("all", "tested"):
        tp, fp = c[f"{scope}_tp"], c[f"{scope}_fp"]
        out[scope] = {"proposals": tp + fp, "tp": tp, "fp": fp, "tp_kept": c[f"{scope}_tp_kept"],
                      "fp_zeroed": fp - c[f"{scope}_fp_kept"],
                      "tp_kept_share": round(c[f"{scope}_tp_kept"] / tp, 4) if tp else None,
                      "fp_zeroed_share": round((fp - c[f"{scope}_fp_kept"]) / fp, 4) if fp else None,
                      "precision_before": round(tp / (tp + fp), 4) if tp + fp else None,
                      "precision_after": round(c[f"{scope}_tp_kept"] / max(c[f"{scope}_tp_kept"] + c[f"{scope}_fp_kept"], 1), 4)
                      if tp + fp else None}
    out["all"]["ground_truth"] = c["ground_truth"]
    out["all"]["recall"] = round(c["tp_in_range"] / c["ground_truth"], 4) if c["ground_truth"] else None
    return out
