"""Forecasting mAP (mAP_f, Peri et al. 2022) with the semantics of av2 0.3.6 `evaluation/forecasting/eval.py`.

    result = forecast_map(load_ground_truth(gt_obj), load_predictions(pred_obj, gt), ForecastSettings())
    result.paper["mAP_f"], result.av2["mAP_F"], result.cells["REGULAR_VEHICLE"]["linear"].mAP_F

What av2 does, and so what this does (docs/metrics.md has the full list):
- GT agent = a box with at least one future step; its future is the same track's positions in the
  following frames, up to N, stopping at the first frame without it. Frames without such an agent are
  not evaluated (their predictions are ignored). Range: distance to ego < max_range_m, both sides.
- Per class c, profile p, threshold th: GT of c with profile p; all predictions of c, by detection score
  descending (ties: later first); each takes the nearest free GT of its frame and matches iff the
  distance < th; the GT is then taken. A match is a TP iff the chosen mode's point at the GT's last future
  step is within th + scalar * v_class; otherwise it is a FP. An unmatched prediction is a FP for p only
  if its own profile is p.
- top_k = 1: the highest-score mode; top_k = 5: of the first five modes, the one with the lowest ADE.
- AP: 101-point interpolated (ap.av2_ap); AP_f(c, p) = mean over the thresholds; ADE / FDE of the
  matches in the 2 m run, capped at 50 m (50 when there is no TP; nan without GT).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from ..errors import BadInput
from .ap import av2_ap
from .classes import AV2_CATEGORIES, CATEGORY_TO_VELOCITY_M_PER_S, canonical, project_name
from .layout import GroundTruth, Predictions
from .matching import greedy_match, score_order
from .profiles import PROFILES, PredictionScalar, Scaling, classify, forecast_scalar, scalar_at

_SPEED = np.array([CATEGORY_TO_VELOCITY_M_PER_S[c] for c in AV2_CATEGORIES])


@dataclass(frozen=True)
class ForecastSettings:
    top_k: int = 5
    horizon_steps: int = 6  # N: av2 uses 6 (3 s); the paper's nuScenes setting is 12 (6 s)
    scaling: Scaling = "horizon"
    prediction_scalar: PredictionScalar = "modes"  # av2's quirk: FORECAST_SCALAR[number of modes]
    max_range_m: float = 50.0
    thresholds_m: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    tp_threshold_m: float = 2.0  # the run ADE / FDE come from
    max_displacement_m: float = 50.0

    def __post_init__(self) -> None:
        if self.top_k not in (1, 5):
            raise BadInput(f"top_k {self.top_k} is not supported", "av2 defines top_k 1 and 5 only")
        if not isinstance(self.horizon_steps, int) or self.horizon_steps < 1:
            raise BadInput(f"horizon_steps {self.horizon_steps!r} must be a positive integer")
        if not self.max_range_m > 0:  # NaN too
            raise BadInput(f"max_range_m {self.max_range_m} must be positive (metres from the ego)")
        if self.scaling not in ("horizon", "time"):
            raise BadInput(f"unknown tolerance scaling {self.scaling!r}", "use 'horizon' or 'time'")
        if self.prediction_scalar not in ("modes", "steps"):
            raise BadInput(f"unknown prediction_scalar {self.prediction_scalar!r}", "use 'modes' or 'steps'")
        if self.tp_threshold_m not in self.thresholds_m:
            raise BadInput(f"tp_threshold_m {self.tp_threshold_m} is not one of thresholds_m {self.thresholds_m}")

    def describe(self) -> str:
        rule = ("horizon scaling (scalar_j = j / N)" if self.scaling == "horizon"
                else "time-based scaling (scalar_j = t_j / 3 s)")
        return (f"top-{self.top_k}, N = {self.horizon_steps} steps ({self.horizon_steps * 0.5:g} s), {rule}, "
                f"range < {self.max_range_m:g} m, prediction profile scalar at "
                f"{'the number of modes (av2)' if self.prediction_scalar == 'modes' else 'the number of steps'}")


@dataclass
class Cell:
    """One (class, profile) cell."""

    mAP_F: float
    ADE: float
    FDE: float
    ap_per_threshold: dict[float, float]
    num_gt: int
    num_matched: int  # matches in the tp_threshold run (TP or FP)
    num_tp: int  # TPs in the tp_threshold run

    def to_dict(self) -> dict[str, Any]:
        return {"mAP_F": _json(self.mAP_F), "ADE": _json(self.ADE), "FDE": _json(self.FDE),
                "AP_per_threshold": {f"{k:g}": _json(v) for k, v in self.ap_per_threshold.items()},
                "num_gt": self.num_gt, "num_matched": self.num_matched, "num_tp": self.num_tp}


@dataclass
class ForecastResult:
    settings: ForecastSettings
    classes: list[str]  # av2 categories, in report order
    cells: dict[str, dict[str, Cell]]  # class -> profile -> cell
    num_gt_frames: int  # frames evaluated (with at least one forecastable GT agent)
    num_predictions: int  # predictions evaluated (at those frames, in range)
    paper: dict[str, Any] = field(default_factory=dict)
    av2: dict[str, float] = field(default_factory=dict)
    unscored: dict[str, str] = field(default_factory=dict)  # class -> why its cells are undefined

    @property
    def notes(self) -> list[str]:
        return list(self.unscored.values())

    def class_map(self, c: str) -> float:
        """Paper-style mAP_f of one class: nan-mean over the three profiles."""
        return self.paper["per_class"][canonical(c)]

    def to_dict(self) -> dict[str, Any]:
        return {
            "settings": {
                "top_k": self.settings.top_k,
                "horizon_steps": self.settings.horizon_steps,
                "tolerance_scaling": self.settings.scaling,
                "prediction_profile_scalar": self.settings.prediction_scalar,
                "max_range_m": self.settings.max_range_m,
                "thresholds_m": list(self.settings.thresholds_m),
                "description": self.settings.describe(),
            },
            "num_gt_frames": self.num_gt_frames,
            "num_predictions": self.num_predictions,
            "cells": {c: {p: cell.to_dict() for p, cell in prof.items()} for c, prof in self.cells.items()},
            "paper": {
                "per_class": {c: _json(v) for c, v in self.paper["per_class"].items()},
                "per_profile": {p: _json(v) for p, v in self.paper["per_profile"].items()},
                "mAP_f": _json(self.paper["mAP_f"]),
            },
            "av2": {k: _json(v) for k, v in self.av2.items()},
            "notes": self.notes,
        }


def _json(v: float) -> float | None:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def nanmean(values: Iterable[float]) -> float:
    a = np.asarray(list(values), dtype=np.float64)
    if a.size == 0 or np.isnan(a).all():
        return float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(np.nanmean(a))


@dataclass
class _Agents:
    """GT agents that av2 evaluates, and their futures."""

    box: np.ndarray  # (A,) GT box index
    frame: np.ndarray  # (A,)
    cat: np.ndarray
    xy: np.ndarray  # (A, 2)
    future: np.ndarray  # (A, N, 2), nan beyond length
    length: np.ndarray  # (A,) number of future steps, 1..N
    profile: np.ndarray  # (A,)


def forecast_agents(gt: GroundTruth, horizon_steps: int, scaling: Scaling, max_range_m: float
                    ) -> tuple[_Agents, np.ndarray, np.ndarray]:
    """The GT agents av2 evaluates (in range), the frames it evaluates (bool (F,)), and the ego position
    each evaluated frame gives its predictions for the range filter ((F, 2))."""
    n = horizon_steps
    succ = gt.successor(1)
    chain = np.full((len(succ), n), -1, dtype=np.int64)
    if len(succ):
        chain[:, 0] = succ
        for j in range(1, n):
            prev = chain[:, j - 1]
            chain[:, j] = np.where(prev >= 0, succ[np.maximum(prev, 0)], -1)
    length = (chain >= 0).sum(axis=1)
    forecastable = length >= 1
    evaluated = np.zeros(gt.num_frames, dtype=bool)
    evaluated[gt.box_frame[forecastable]] = True
    in_range = np.linalg.norm(gt.box_xy - gt.box_ego, axis=-1) < max_range_m
    keep = forecastable & in_range
    # av2 copies the ego position of the first (in range) agent of the frame onto its predictions.
    pred_ego = np.full((gt.num_frames, 2), np.nan)
    for mask in (forecastable, keep):  # the second pass overwrites: the first in-range agent wins
        idx = np.flatnonzero(mask)
        frames, first = np.unique(gt.box_frame[idx], return_index=True)
        pred_ego[frames] = gt.box_ego[idx[first]]
    box = np.flatnonzero(keep)
    L = length[box]
    fut = np.full((len(box), n, 2), np.nan)
    valid = chain[box] >= 0
    fut[valid] = gt.box_xy[chain[box][valid]]
    cat = gt.box_cat[box]
    xy = gt.box_xy[box]
    if len(box):
        final = fut[np.arange(len(box)), L - 1]
        thr = 1.0 + forecast_scalar(n, scaling)[L] * _SPEED[cat]
        profile = classify(xy, fut[:, 0], final, L, thr)
    else:
        profile = np.zeros(0, dtype=np.int64)
    return _Agents(box, gt.box_frame[box], cat, xy, fut, L, profile), evaluated, pred_ego


def forecast_map(gt: GroundTruth, preds: Predictions, settings: ForecastSettings | None = None,
                 classes: Iterable[str] | None = None) -> ForecastResult:
    """mAP_f, ADE and FDE per (class, profile), with both aggregations (see the module docstring).

    `classes`: the classes to report (any vocabulary); default: every class in the GT or the predictions.
    """
    s = settings or ForecastSettings()
    n = s.horizon_steps
    agents, evaluated, pred_ego = forecast_agents(gt, n, s.scaling, s.max_range_m)

    # Predictions av2 evaluates: at evaluated frames, within range of the frame's ego.
    at_frame = evaluated[preds.frame] if len(preds) else np.zeros(0, dtype=bool)
    ego = pred_ego[preds.frame] if len(preds) else np.zeros((0, 2))
    keep = at_frame & (np.linalg.norm(preds.xy - ego, axis=-1) < s.max_range_m)
    kept = np.flatnonzero(keep)
    p = preds.subset(kept)
    _check_predictions(p, gt, s)
    modes, mode_scores = p.stacked_modes(n)  # (P, K, N, 2), (P, K)
    best = mode_scores.argmax(axis=1) if len(p) else np.zeros(0, dtype=np.int64)
    pred_profile = _prediction_profiles(p, best, s)

    if classes is None:
        present = set(gt.box_cat.tolist()) | set(preds.cat.tolist())
        cats = [AV2_CATEGORIES[i] for i in sorted(present)]
    else:
        cats = list(dict.fromkeys(canonical(c, "classes") for c in classes))
    cat_index = {c: i for i, c in enumerate(AV2_CATEGORIES)}
    th = np.asarray(s.thresholds_m, dtype=np.float64)
    scal = forecast_scalar(n, s.scaling)
    cells: dict[str, dict[str, Cell]] = {}
    for c in cats:
        ci = cat_index[c]
        v = CATEGORY_TO_VELOCITY_M_PER_S[c]
        pidx = np.flatnonzero(p.cat == ci)
        gidx = np.flatnonzero(agents.cat == ci)
        order = score_order(p.score[pidx])
        # configurations: profile-major, threshold-minor
        eligible = np.stack([agents.profile[gidx] == k for k in range(3) for _ in th]) \
            if len(gidx) else np.zeros((3 * len(th), 0), dtype=bool)
        thresholds = np.tile(th, 3)
        match = greedy_match(p.frame[pidx], p.xy[pidx], order, agents.frame[gidx], agents.xy[gidx], eligible,
                             thresholds)  # (C, P_c) local GT index or -1
        ade, fde = _pair_errors(match, pidx, gidx, agents, modes, best, s.top_k)
        cells[c] = {}
        for k, prof in enumerate(PROFILES):
            num_gt = int((agents.profile[gidx] == k).sum())
            aps: dict[float, float] = {}
            ade_c = fde_c = float("nan")
            n_matched = n_tp = 0
            for ti, t in enumerate(th):
                cfg = k * len(th) + ti
                m = match[cfg][order]  # in rank order
                matched = m >= 0
                gl = np.maximum(m, 0)
                L = agents.length[gidx][gl] if len(gidx) else np.ones(len(m), dtype=np.int64)
                tol = t + scal[L] * v
                pair_fde = fde[cfg][order]
                tp = matched & (pair_fde < tol)
                counted = matched | (pred_profile[pidx][order] == k)
                tp_sel, fp_sel = tp[counted], (~tp)[counted]
                aps[float(t)] = av2_ap(tp_sel, fp_sel, num_gt)
                if t == s.tp_threshold_m:
                    n_matched, n_tp = int(matched.sum()), int(tp.sum())
                    if num_gt == 0:
                        ade_c = fde_c = float("nan")
                    elif n_tp == 0:
                        ade_c = fde_c = s.max_displacement_m
                    else:
                        ade_c = min(float(np.mean(ade[cfg][order][matched])), s.max_displacement_m)
                        fde_c = min(float(np.mean(pair_fde[matched])), s.max_displacement_m)
            cells[c][prof] = Cell(float(np.mean(list(aps.values()))), ade_c, fde_c, aps, num_gt, n_matched, n_tp)
    result = ForecastResult(s, cats, cells, int(evaluated.sum()), len(p))
    result.paper = {
        "per_class": {c: nanmean(cells[c][pr].mAP_F for pr in PROFILES) for c in cats},
        "per_profile": {pr: nanmean(cells[c][pr].mAP_F for c in cats) for pr in PROFILES},
    }
    result.paper["mAP_f"] = nanmean(result.paper["per_class"].values())
    result.av2 = {k: nanmean(getattr(cells[c][pr], k) for c in cats for pr in PROFILES)
                  for k in ("mAP_F", "ADE", "FDE")}
    result.unscored = _unscored(gt, agents, cats, s)
    return result


def _unscored(gt: GroundTruth, agents: _Agents, cats: list[str], s: ForecastSettings) -> dict[str, str]:
    """Why a class has no AP_f at all: a table of dashes must not read as 'zero' or go unexplained."""
    out = {}
    for c in cats:
        ci = AV2_CATEGORIES.index(c)
        if (agents.cat == ci).any():
            continue
        boxes = int((gt.box_cat == ci).sum())
        if boxes == 0:
            out[c] = (f"No ground truth of {project_name(c)} in {gt.num_frames} frames: its scores are undefined "
                      "(–), not zero; check --classes and that the data is labelled for them.")
        else:
            out[c] = (f"{project_name(c)}: {boxes} ground-truth boxes, none within {s.max_range_m:g} m with a "
                      "later frame of the same track to forecast: its AP_f is undefined (–), not zero.")
    return out


def _check_predictions(p: Predictions, gt: GroundTruth, s: ForecastSettings) -> None:
    n = s.horizon_steps
    for i, (m, sc) in enumerate(zip(p.modes, p.mode_scores)):
        k, t = m.shape[0], m.shape[1]
        if t < n:
            raise BadInput(f"{p.where(i, gt)}: field 'prediction_m' has {t} steps, the horizon is {n}",
                           "predict at least horizon_steps steps or lower --horizon-steps")
        if k < s.top_k:
            raise BadInput(f"{p.where(i, gt)}: field 'prediction_m' has {k} modes, top-{s.top_k} needs "
                           f"at least {s.top_k}")
        if s.prediction_scalar == "modes" and k > n:
            raise BadInput(f"{p.where(i, gt)}: field 'prediction_m' has {k} modes; av2's prediction-profile "
                           f"rule indexes FORECAST_SCALAR by the number of modes and supports at most N = {n}",
                           "submit at most N modes, or use prediction_scalar='steps'")


def _prediction_profiles(p: Predictions, best: np.ndarray, s: ForecastSettings) -> np.ndarray:
    """Profile of each prediction's highest-score mode over all its steps (av2 `trajectory_type`)."""
    if len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    first = np.stack([m[b, 0] for m, b in zip(p.modes, best)])
    final = np.stack([m[b, -1] for m, b in zip(p.modes, best)])
    steps = np.array([m.shape[1] for m in p.modes])
    k = np.array([m.shape[0] for m in p.modes])
    idx = k if s.prediction_scalar == "modes" else steps
    thr = 1.0 + scalar_at(idx, s.horizon_steps, s.scaling) * _SPEED[p.cat]
    return classify(p.xy, first, final, steps, thr)


def _pair_errors(match: np.ndarray, pidx: np.ndarray, gidx: np.ndarray, agents: _Agents, modes: np.ndarray,
                 best: np.ndarray, top_k: int) -> tuple[np.ndarray, np.ndarray]:
    """ADE and FDE (at the GT's last step) of every matched (prediction, GT) pair: (C, P_c) each, nan
    where unmatched. top_k = 1 uses the highest-score mode; 5 the lowest-ADE mode of the first five."""
    ade = np.full(match.shape, np.nan)
    fde = np.full(match.shape, np.nan)
    cc, pp = np.nonzero(match >= 0)
    if len(cc) == 0:
        return ade, fde
    pairs, inverse = np.unique(np.stack([pp, match[cc, pp]], axis=1), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    pl, gl = pairs[:, 0], pairs[:, 1]
    pi, ga = pidx[pl], gidx[gl]
    L = agents.length[ga]
    fut = agents.future[ga]  # (M, N, 2)
    n = fut.shape[1]
    valid = np.arange(n)[None, :] < L[:, None]  # (M, N)
    if top_k == 1:
        cand = modes[pi, best[pi]][:, None]  # (M, 1, N, 2)
    else:
        cand = modes[pi, :top_k]  # (M, 5, N, 2)
    diff = cand - fut[:, None]
    dist = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1])  # (M, k, N)
    per_mode_ade = np.where(valid[:, None], dist, 0.0).sum(axis=-1) / L[:, None]
    choice = per_mode_ade.argmin(axis=1)
    rows = np.arange(len(pairs))
    pair_ade = per_mode_ade[rows, choice]
    pair_fde = dist[rows, choice, L - 1]
    ade[cc, pp] = pair_ade[inverse]
    fde[cc, pp] = pair_fde[inverse]
    return ade, fde
