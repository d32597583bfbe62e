"""AMOTA, nuScenes tracking (devkit `TrackingEvaluation` with py-motmetrics' `MOTAccumulator`).

Per class, with centre distance on x, y and a 2 m gate (pairs at >= 2 m cannot be associated):
1. Range filter (nuScenes class ranges, classes.DETECTION_RANGE_M), then prediction scores replaced by
   the mean score of their track, then gaps inside every track, GT and predicted, filled by linear
   interpolation, with the devkit's weights: the box at t between t_l and t_r is
   (1 - a) * left + a * right with a = (t_r - t) / (t_r - t_l) (sic: the weights are swapped, and we keep
   that, so the numbers agree with nuScenes'). The filled box takes the right box's class.
2. A first pass with every prediction collects the scores of the matched predictions; the score
   thresholds are those reaching recall 0.1, 0.1 + 0.9/39, ..., 1 (40 values), nan where a recall is not
   reached.
3. For each threshold: keep predictions with score >= threshold and associate frame by frame: first keep
   each GT's previous hypothesis when it is still within the gate, then Hungarian matching of the rest; a
   GT matched to a hypothesis other than its previous one is an identity switch.
   MOTAR = max(0, 1 - (FN + IDS + FP - (1 - r) P) / (r P)) with r = matches / P, matches excluding
   switches (the devkit's measured recall); nan when there is no match.
4. AMOTA = mean of MOTAR over the 40 thresholds, unreached or nan ones counting 0; nan without GT.

One difference from motmetrics 1.1.3: when two GT objects last matched the same hypothesis, the second
cannot re-take it in step 3 once the first has (motmetrics' masked-array test could let it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..errors import BadInput
from .classes import AV2_CATEGORIES, canonical, detection_range
from .forecast import nanmean
from .layout import GroundTruth, Predictions

NUM_THRESHOLDS = 40
MIN_RECALL = 0.1
_BIG = 1e6  # cost of a gated pair: larger than any sum of real costs (< 2 m each)


@dataclass(frozen=True)
class TrackingSettings:
    distance_m: float = 2.0
    max_range_m: float | None = None  # None: the nuScenes range of each class


@dataclass
class ClassTracking:
    amota: float
    num_gt: int
    recall_thresholds: list[float]
    motar: list[float]  # per recall threshold (nan: unreached or no match)
    id_switches: int  # at the lowest score threshold reached (highest recall); 0 if none

    def to_dict(self) -> dict[str, Any]:
        def j(v: float) -> float | None:
            return None if math.isnan(v) else v

        return {"AMOTA": j(self.amota), "num_gt": self.num_gt, "id_switches": self.id_switches,
                "MOTAR": [j(v) for v in self.motar]}


@dataclass
class TrackingResult:
    settings: TrackingSettings
    per_class: dict[str, ClassTracking]

    @property
    def amota(self) -> float:
        return nanmean(c.amota for c in self.per_class.values())

    def to_dict(self) -> dict[str, Any]:
        a = self.amota
        return {"per_class": {c: v.to_dict() for c, v in self.per_class.items()}, "AMOTA": None if math.isnan(a) else a}


@dataclass
class _Boxes:
    frame: np.ndarray
    track: np.ndarray
    cat: np.ndarray
    xy: np.ndarray
    score: np.ndarray


def _interpolate(b: _Boxes, frame_ts: np.ndarray) -> _Boxes:
    """Fill the frames a track skips between two of its boxes (nuScenes `interpolate_tracks`)."""
    if len(b.frame) == 0:
        return b
    order = np.lexsort((b.frame, b.track))
    tr, fr = b.track[order], b.frame[order]
    gap = np.flatnonzero((tr[1:] == tr[:-1]) & (fr[1:] - fr[:-1] > 1))
    add_f, add_left, add_right = [], [], []
    for k in gap:
        left, right = order[k], order[k + 1]
        for f in range(int(fr[k]) + 1, int(fr[k + 1])):
            add_f.append(f)
            add_left.append(left)
            add_right.append(right)
    if not add_f:
        return b
    f_new = np.asarray(add_f)
    left, right = np.asarray(add_left), np.asarray(add_right)
    t, tl, tr_ = frame_ts[f_new], frame_ts[b.frame[left]], frame_ts[b.frame[right]]
    a = ((tr_ - t) / (tr_ - tl)).astype(np.float64)  # the devkit's "right_ratio"
    xy = (1.0 - a)[:, None] * b.xy[left] + a[:, None] * b.xy[right]
    score = (1.0 - a) * b.score[left] + a * b.score[right]
    # appended after the frame's own boxes, as the devkit appends them to the frame's list
    frame = np.concatenate([b.frame, f_new])
    keep = np.argsort(frame, kind="stable")
    return _Boxes(frame[keep], np.concatenate([b.track, b.track[right]])[keep],
                  np.concatenate([b.cat, b.cat[right]])[keep], np.concatenate([b.xy, xy])[keep],
                  np.concatenate([b.score, score])[keep])


@dataclass
class _Frame:
    """One frame of one class: GT track ids, hypothesis ids and scores, and which pairs are within the gate."""

    gids: list[int]
    hids: np.ndarray
    hsc: np.ndarray
    d: np.ndarray  # (G, H) distances
    ok: np.ndarray  # (G, H) d < gate


def _frames(g: _Boxes, h: _Boxes, num_frames: int, gate: float) -> list[_Frame]:
    """Per-frame association inputs (boxes in list order; both sorted by frame), computed once per class."""
    gb = np.searchsorted(g.frame, np.arange(num_frames + 1))
    hb = np.searchsorted(h.frame, np.arange(num_frames + 1))
    out = []
    for f in range(num_frames):
        gs, ge, hs, he = gb[f], gb[f + 1], hb[f], hb[f + 1]
        diff = g.xy[gs:ge, None, :] - h.xy[None, hs:he, :]
        d = np.sqrt((diff * diff).sum(-1))
        out.append(_Frame(g.track[gs:ge].tolist(), h.track[hs:he], h.score[hs:he], d, d < gate))
    return out


def _accumulate(frames_by_log: list[list[int]], frames: list[_Frame], threshold: float | None
                ) -> tuple[int, int, int, int, list[float]]:
    """One MOT pass: (matches, switches, misses, false positives, scores of the matches)."""
    matches = switches = misses = fps = 0
    scores: list[float] = []
    for log_frames in frames_by_log:
        last: dict[int, int] = {}  # GT track -> hypothesis it was last matched to
        for f in log_frames:
            fr = frames[f]
            hids, hsc, d, ok = fr.hids, fr.hsc, fr.d, fr.ok
            if threshold is not None and len(hids):
                k = hsc >= threshold
                if not k.all():
                    hids, hsc, d, ok = hids[k], hsc[k], d[:, k], ok[:, k]
            ng, nh = len(fr.gids), len(hids)
            if ng == 0 or nh == 0:
                misses += ng
                fps += nh
                continue
            g_done = np.zeros(ng, dtype=bool)
            h_done = np.zeros(nh, dtype=bool)
            pos = {h: j for j, h in enumerate(hids.tolist())}
            done = 0
            for i, o in enumerate(fr.gids):  # 1. keep the previous association where still valid
                j = pos.get(last.get(o, -1))
                if j is not None and not h_done[j] and ok[i, j]:
                    g_done[i] = h_done[j] = True
                    matches += 1
                    done += 1
                    scores.append(float(hsc[j]))
            free = ok & ~g_done[:, None] & ~h_done[None, :] if done else ok
            if free.any():  # 2. Hungarian on the rest
                rows, cols = linear_sum_assignment(np.where(free, d, _BIG))
                for i, j in zip(rows.tolist(), cols.tolist()):
                    if not free[i, j]:
                        continue
                    o, h = fr.gids[i], int(hids[j])
                    if o in last and last[o] != h:
                        switches += 1
                    else:
                        matches += 1
                        scores.append(float(hsc[j]))
                    last[o] = h
                    done += 1
            misses += ng - done
            fps += nh - done
    return matches, switches, misses, fps, scores


def _motar(matches: int, switches: int, misses: int, fps: int, num_gt: int) -> float:
    recall = matches / num_gt
    nominator = (misses + switches + fps) - (1 - recall) * num_gt
    denominator = recall * num_gt
    if denominator == 0:
        return float("nan")
    return max(0.0, 1 - nominator / denominator)


def amota(gt: GroundTruth, preds: Predictions, settings: TrackingSettings | None = None,
          classes: Iterable[str] | None = None) -> TrackingResult:
    """AMOTA per class (default: every class in the GT) and their mean. Predictions need track ids."""
    s = settings or TrackingSettings()
    if len(preds) and not preds.has_tracks:
        raise BadInput("predictions: AMOTA needs a 'track_id' on every predicted agent",
                       "the model's track ids (instance bank) go into each agent's track_id")
    cats = ([AV2_CATEGORIES[i] for i in sorted(set(gt.box_cat.tolist()))] if classes is None
            else list(dict.fromkeys(canonical(c, "classes") for c in classes)))
    rng = np.array([s.max_range_m if s.max_range_m is not None else detection_range(c) for c in AV2_CATEGORIES])
    g_keep = np.linalg.norm(gt.box_xy - gt.box_ego, axis=-1) < rng[gt.box_cat]
    ego = gt.frame_ego[preds.frame] if len(preds) else np.zeros((0, 2))
    p_keep = np.linalg.norm(preds.xy - ego, axis=-1) < rng[preds.cat] if len(preds) else np.zeros(0, bool)
    gb = _Boxes(gt.box_frame[g_keep], gt.box_track[g_keep], gt.box_cat[g_keep], gt.box_xy[g_keep],
                np.full(int(g_keep.sum()), -1.0))
    pf, pt = preds.frame[p_keep], preds.track[p_keep]
    ps = preds.score[p_keep]
    if len(pt):  # every box gets its track's mean score
        uniq, inv = np.unique(pt, return_inverse=True)
        ps = (np.bincount(inv, weights=ps) / np.bincount(inv))[inv]
    pb = _Boxes(pf, pt, preds.cat[p_keep], preds.xy[p_keep], ps)
    gb, pb = _interpolate(gb, gt.frame_ts), _interpolate(pb, gt.frame_ts)
    frames_by_log = [np.flatnonzero(gt.frame_log == li).tolist() for li in range(len(gt.logs))]
    rec_interp = np.linspace(MIN_RECALL, 1, NUM_THRESHOLDS).round(12)
    out: dict[str, ClassTracking] = {}
    cat_index = {c: i for i, c in enumerate(AV2_CATEGORIES)}
    for c in cats:
        ci = cat_index[c]
        gc = _select(gb, gb.cat == ci)
        pc = _select(pb, pb.cat == ci)
        num_gt = len(gc.frame)
        if num_gt == 0:
            out[c] = ClassTracking(float("nan"), 0, rec_interp.tolist(), [float("nan")] * NUM_THRESHOLDS, 0)
            continue
        frames = _frames(gc, pc, gt.num_frames, s.distance_m)
        *_, scores = _accumulate(frames_by_log, frames, None)
        motar = [float("nan")] * NUM_THRESHOLDS
        switches_at_lowest = 0
        if scores:
            sc = np.sort(np.asarray(scores))[::-1]
            rec = np.arange(1, len(sc) + 1) / num_gt
            thresholds = np.interp(rec_interp, rec, sc, right=0)
            thresholds[rec_interp > rec.max()] = np.nan
            cache: dict[float, tuple[float, int]] = {}
            for t_i, t in enumerate(thresholds.tolist()):
                if math.isnan(t):
                    continue
                if t not in cache:
                    m, sw, mi, fp, _ = _accumulate(frames_by_log, frames, t)
                    cache[t] = (_motar(m, sw, mi, fp, num_gt), sw)
                motar[t_i] = cache[t][0]
            reached = [t for t in thresholds.tolist() if not math.isnan(t)]
            if reached:
                switches_at_lowest = cache[min(reached)][1]
        value = float(np.mean([0.0 if math.isnan(v) else v for v in motar]))
        out[c] = ClassTracking(value, num_gt, rec_interp.tolist(), motar, switches_at_lowest)
    return TrackingResult(s, out)


def _select(b: _Boxes, keep: np.ndarray) -> _Boxes:
    return _Boxes(b.frame[keep], b.track[keep], b.cat[keep], b.xy[keep], b.score[keep])
