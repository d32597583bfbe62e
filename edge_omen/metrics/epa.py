"""EPA, end-to-end prediction accuracy (ViP3D), per class, pooled and averaged over classes.

Per frame and class (ViP3D's released `prediction_eval.py`, with classes filtered first):
- Hungarian matching of predictions to GT on current-position distance: costs above `match_threshold_m`
  are replaced by 10000 before scipy's `linear_sum_assignment`, and a pair counts only if its distance is
  <= match_threshold_m. Every GT of the frame takes part, whether or not its future is known.
- A matched GT whose track is present `horizon_steps` frames later (the last step; gaps before it are
  allowed) is a hit if the best of the K modes ends within `hit_threshold_m` of it (minFDE <= 2 m).
- EPA = (sum hits - fp_penalty * sum unmatched predictions) / sum GT with a valid last step.
- Frames with no GT of the class are skipped, so their predictions cost nothing (as in ViP3D).

ViP3D clamps EPA at 0; the paper's Table I reports negative EPA, so `clamp` defaults to False. Only
predictions with detection score >= `score_threshold` are submitted: EPA charges every prediction, so the
threshold changes the result (a model that submits everything is punished); reports name it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..errors import BadInput
from .classes import AV2_CATEGORIES, canonical
from .forecast import nanmean
from .layout import GroundTruth, Predictions

_GATED_COST = 10000.0


@dataclass(frozen=True)
class EpaSettings:
    horizon_steps: int = 12  # the last step: 6 s at 2 Hz, as in ViP3D and the paper
    score_threshold: float = 0.3
    match_threshold_m: float = 2.0
    hit_threshold_m: float = 2.0
    fp_penalty: float = 0.5
    max_range_m: float = 50.0
    clamp: bool = False

    def describe(self) -> str:
        return (f"EPA at step {self.horizon_steps} ({self.horizon_steps * 0.5:g} s), predictions with score >= "
                f"{self.score_threshold:g}, {'clamped at 0' if self.clamp else 'unclamped'}")


@dataclass
class EpaCounts:
    hits: int = 0
    matched: int = 0
    unmatched_predictions: int = 0
    gt_valid: int = 0  # GT with a valid last step
    penalty: float = 0.5
    clamp: bool = False

    @property
    def epa(self) -> float:
        if self.gt_valid == 0:
            return float("nan")
        v = (self.hits - self.penalty * self.unmatched_predictions) / self.gt_valid
        return max(v, 0.0) if self.clamp else v

    def __add__(self, o: EpaCounts) -> EpaCounts:
        return EpaCounts(self.hits + o.hits, self.matched + o.matched,
                         self.unmatched_predictions + o.unmatched_predictions, self.gt_valid + o.gt_valid,
                         self.penalty, self.clamp)

    def to_dict(self) -> dict[str, Any]:
        e = self.epa
        return {"EPA": None if math.isnan(e) else e, "hits": self.hits, "matched": self.matched,
                "unmatched_predictions": self.unmatched_predictions, "gt_with_last_step": self.gt_valid}


@dataclass
class EpaResult:
    settings: EpaSettings
    per_class: dict[str, EpaCounts]
    pooled: EpaCounts = field(default_factory=EpaCounts)

    @property
    def mean(self) -> float:
        """Mean of the per-class EPA over classes with GT (what a table's "All" column shows)."""
        return nanmean(c.epa for c in self.per_class.values())

    def to_dict(self) -> dict[str, Any]:
        m = self.mean
        return {"settings": {"horizon_steps": self.settings.horizon_steps,
                             "score_threshold": self.settings.score_threshold,
                             "clamped": self.settings.clamp, "description": self.settings.describe()},
                "per_class": {c: v.to_dict() for c, v in self.per_class.items()},
                "pooled": self.pooled.to_dict(), "mean": None if math.isnan(m) else m}


def epa(gt: GroundTruth, preds: Predictions, settings: EpaSettings | None = None,
        classes: Iterable[str] | None = None) -> EpaResult:
    """EPA per class (default: every class in the GT), pooled (counts summed) and averaged."""
    s = settings or EpaSettings()
    n = s.horizon_steps
    cats = ([AV2_CATEGORIES[i] for i in sorted(set(gt.box_cat.tolist()))] if classes is None
            else list(dict.fromkeys(canonical(c, "classes") for c in classes)))
    gt_in = np.linalg.norm(gt.box_xy - gt.box_ego, axis=-1) < s.max_range_m
    last = gt.successor(n)
    ego = gt.frame_ego[preds.frame] if len(preds) else np.zeros((0, 2))
    keep = (preds.score >= s.score_threshold) & (np.linalg.norm(preds.xy - ego, axis=-1) < s.max_range_m)
    p = preds.subset(np.flatnonzero(keep))
    for i, m in enumerate(p.modes):
        if m.shape[1] < n:
            raise BadInput(f"{p.where(i, gt)}: field 'prediction_m' has {m.shape[1]} steps, EPA needs {n}")
    end = np.stack([m[:, n - 1] for m in p.modes]) if len(p) and len({m.shape[0] for m in p.modes}) == 1 \
        else None
    result = EpaResult(s, {}, EpaCounts(penalty=s.fp_penalty, clamp=s.clamp))
    cat_index = {c: i for i, c in enumerate(AV2_CATEGORIES)}
    for c in cats:
        ci = cat_index[c]
        counts = EpaCounts(penalty=s.fp_penalty, clamp=s.clamp)
        g_all = np.flatnonzero(gt_in & (gt.box_cat == ci))
        p_all = np.flatnonzero(p.cat == ci)
        g_frames = gt.box_frame[g_all]
        p_frames = p.frame[p_all]
        for f in np.unique(g_frames):
            g = g_all[g_frames == f]
            q = p_all[p_frames == f]
            valid = last[g] >= 0
            counts.gt_valid += int(valid.sum())
            if len(q) == 0:
                continue
            diff = p.xy[q][:, None, :] - gt.box_xy[g][None, :, :]
            cost = np.sqrt((diff * diff).sum(-1))  # (P_f, G_f)
            cost[cost > s.match_threshold_m] = _GATED_COST
            rows, cols = linear_sum_assignment(cost)
            ok = cost[rows, cols] <= s.match_threshold_m
            rows, cols = rows[ok], cols[ok]
            counts.matched += len(rows)
            counts.unmatched_predictions += len(q) - len(rows)
            hit_rows, hit_cols = rows[valid[cols]], cols[valid[cols]]
            if len(hit_rows):
                target = gt.box_xy[last[g[hit_cols]]]  # (H, 2)
                ends = end[q[hit_rows]] if end is not None else [p.modes[i][:, n - 1] for i in q[hit_rows]]
                min_fde = np.array([np.sqrt(((e - t) ** 2).sum(-1)).min() for e, t in zip(ends, target)])
                counts.hits += int((min_fde <= s.hit_threshold_m).sum())
        result.per_class[c] = counts
        result.pooled = result.pooled + counts
    return result
