"""Detection AP, nuScenes style, over the evaluated classes only.

Per class: predictions sorted by detection score (descending; ties: later first), each matched greedily
to the nearest free GT box of its frame by centre distance (x, y), a match iff the distance < threshold,
for thresholds 0.5 / 1 / 2 / 4 m. Precision is interpolated at 101 recall points (no envelope), the
points at recall <= 0.1 are dropped and AP = mean(max(p - 0.1, 0)) / 0.9 (nuScenes devkit `calc_ap`).
Class AP = mean over the thresholds; mAP = mean over the classes that have GT.

Differences from the devkit, on purpose: only the classes given (those learned so far) are averaged, and a
class without GT is nan and left out, where the devkit averages its 10 classes with absent ones at 0; no
lidar-point filter (there is no lidar); the range is the nuScenes class range (classes.DETECTION_RANGE_M)
measured from the ego position of the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from .ap import nuscenes_ap
from .classes import AV2_CATEGORIES, canonical, detection_range
from .forecast import nanmean
from .layout import GroundTruth, Predictions
from .matching import greedy_match, score_order


@dataclass(frozen=True)
class DetectionSettings:
    thresholds_m: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    max_range_m: float | None = None  # None: the nuScenes range of each class


@dataclass
class DetectionResult:
    settings: DetectionSettings
    ap: dict[str, dict[float, float]]  # class -> threshold -> AP
    num_gt: dict[str, int]

    @property
    def per_class(self) -> dict[str, float]:
        return {c: float(np.mean(list(v.values()))) for c, v in self.ap.items()}

    @property
    def mAP(self) -> float:
        return nanmean(self.per_class.values())

    def to_dict(self) -> dict[str, Any]:
        def j(v: float) -> float | None:
            return None if math.isnan(v) else v

        return {"per_class": {c: {"AP": j(v), "AP_per_threshold": {f"{t:g}": j(a) for t, a in self.ap[c].items()},
                                  "num_gt": self.num_gt[c]} for c, v in self.per_class.items()},
                "mAP": j(self.mAP)}


def detection_ap(gt: GroundTruth, preds: Predictions, settings: DetectionSettings | None = None,
                 classes: Iterable[str] | None = None) -> DetectionResult:
    """nuScenes-style AP per class (default: every class in the GT) and their mean."""
    s = settings or DetectionSettings()
    cats = ([AV2_CATEGORIES[i] for i in sorted(set(gt.box_cat.tolist()))] if classes is None
            else list(dict.fromkeys(canonical(c, "classes") for c in classes)))
    cat_index = {c: i for i, c in enumerate(AV2_CATEGORIES)}
    gt_dist = np.linalg.norm(gt.box_xy - gt.box_ego, axis=-1)
    ego = gt.frame_ego[preds.frame] if len(preds) else np.zeros((0, 2))
    pred_dist = np.linalg.norm(preds.xy - ego, axis=-1)
    th = np.asarray(s.thresholds_m, dtype=np.float64)
    ap: dict[str, dict[float, float]] = {}
    num_gt: dict[str, int] = {}
    for c in cats:
        rng = s.max_range_m if s.max_range_m is not None else detection_range(c)
        ci = cat_index[c]
        g = np.flatnonzero((gt.box_cat == ci) & (gt_dist < rng))
        q = np.flatnonzero((preds.cat == ci) & (pred_dist < rng))
        order = score_order(preds.score[q])
        match = greedy_match(preds.frame[q], preds.xy[q], order, gt.box_frame[g], gt.box_xy[g],
                             np.ones((len(th), len(g)), dtype=bool), th)
        num_gt[c] = len(g)
        ap[c] = {}
        for ti, t in enumerate(th):
            tp = match[ti][order] >= 0
            ap[c][float(t)] = nuscenes_ap(tp, ~tp, len(g))
    return DetectionResult(s, ap, num_gt)
