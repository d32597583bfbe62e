"""The trial: the new model rides along in shadow on recent drives before it is committed.

No labels are needed: both models run over the same recorded keyframes, in turn; the new one must be
about as fast (`trial_max_latency_ratio`) and must still see the old classes where the active model sees
them (`trial_min_agreement`: the share of the active model's confident old-class detections the new
model matches within 2 m with the same class) — a label-free check of forgetting on this vehicle's roads.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from ..config import DaemonConfig
from ..model.checkpoint import load_checkpoint
from ..model.inference import Tracker
from ..prediction import Prediction
from ..sequence.reader import SequenceReader

MATCH_M = 2.0
CONFIDENT = 0.3


@dataclass
class TrialResult:
    passed: bool
    reasons: list[str] = field(default_factory=list)
    keyframes: int = 0
    active_ms: float = 0.0  # mean inference time per keyframe (each sequence's first one not counted)
    new_ms: float = 0.0
    agreement: float = 1.0
    compared: int = 0  # confident old-class detections of the active model
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _ride_along(old: Any, new: Any, paths: list[Path], tick: Callable[[], None]
                ) -> tuple[list[list[Prediction]], list[list[Prediction]], float, float]:
    """Both models over the same keyframes, one keyframe each in turn, so a change of the machine's load
    or thread count during the trial falls on both alike. -> (active's, new's detections per keyframe,
    their mean ms per keyframe; the first keyframe of each sequence, where a tracker starts, not timed)."""
    a_frames: list[list[Prediction]] = []
    n_frames: list[list[Prediction]] = []
    spent = [0.0, 0.0]
    timed = 0
    for p in paths:
        reader = SequenceReader(p)
        trackers = [Tracker(m, tuple(reader.meta.cameras)) for m in (old, new)]
        for k, kf in enumerate(reader.keyframes(with_gt=False)):
            out: list[list[Prediction]] = [[], []]
            for i in ((0, 1) if k % 2 == 0 else (1, 0)):  # who goes first alternates: the first wakes the threads
                t0 = time.perf_counter()
                out[i] = trackers[i].step(kf, str(p))[0]
                if k:
                    spent[i] += time.perf_counter() - t0
            a_frames.append(out[0])
            n_frames.append(out[1])
            timed += k > 0
            tick()
    return a_frames, n_frames, spent[0] * 1000.0 / max(1, timed), spent[1] * 1000.0 / max(1, timed)


def agreement(active: list[list[Prediction]], new: list[list[Prediction]], classes: tuple[str, ...]) -> tuple[float, int]:
    """Share of the active model's confident detections of `classes` that the new model also makes
    (one-to-one, Hungarian on centre distance, within MATCH_M, same class)."""
    hits = total = 0
    for a_frame, n_frame in zip(active, new):
        for c in classes:
            a = np.array([p.center[:2] for p in a_frame if p.label == c and p.score >= CONFIDENT]).reshape(-1, 2)
            n = np.array([p.center[:2] for p in n_frame if p.label == c and p.score >= CONFIDENT / 2]).reshape(-1, 2)
            total += len(a)
            if len(a) and len(n):
                d = np.linalg.norm(a[:, None] - n[None], axis=-1)  # (A, N)
                rows, cols = linear_sum_assignment(d)
                hits += int((d[rows, cols] <= MATCH_M).sum())
    return (hits / total if total else 1.0), total


def trial(active: Path, staged: Path, recent: list[Path], cfg: DaemonConfig,
          progress: Callable[[float], None] | None = None, device: torch.device | None = None) -> TrialResult:
    """`progress(fraction)` after each keyframe (it may raise to stop; a stopped trial starts over)."""
    t0 = time.perf_counter()
    old_model, old_meta, _ = load_checkpoint(active)
    new_model, _, _ = load_checkpoint(staged)
    old_model.to(device)
    new_model.to(device)
    res = TrialResult(passed=True)
    if not recent:
        res.reasons.append("no recent drives recorded: trial skipped")
        return res
    done, total = 0, max(1, sum(SequenceReader(p).keyframe_count() for p in recent))

    def tick() -> None:
        nonlocal done
        done += 1
        if progress:
            progress(min(done / total, 1.0))

    a_frames, n_frames, res.active_ms, res.new_ms = _ride_along(old_model, new_model, recent, tick)
    res.keyframes = len(a_frames)
    res.agreement, res.compared = agreement(a_frames, n_frames, tuple(old_meta.classes))
    if res.new_ms > cfg.trial_max_latency_ratio * res.active_ms:
        res.passed = False
        res.reasons.append(f"inference {res.new_ms:.0f} ms per keyframe against {res.active_ms:.0f} ms "
                           f"(allowed x{cfg.trial_max_latency_ratio:g})")
    if res.agreement < cfg.trial_min_agreement:
        res.passed = False
        res.reasons.append(f"the new model agrees on {res.agreement:.0%} of the active model's old-class "
                           f"detections (needs {cfg.trial_min_agreement:.0%})")
    if res.compared == 0:
        res.reasons.append("the active model detected no old-class object on the recent drives: agreement not measured")
    res.seconds = time.perf_counter() - t0
    return res
