"""Proposals + the filter's votes -> one label set per new sequence (the store's label-set format).

Every proposal becomes a label: weight 1 if the filter confirmed it or its track was already confirmed
(skipped), weight 0 if no mask confirmed it (it still joins the matching in training), weight 1 for all
when the method does not filter. Each label carries its score and an explicit future: the future
detections of its track (OMEN, pseudo-labeling-dagger) or the old model's best mode (pseudo-labeling).
The producer records where the labels came from: the model and its classes, theta, the future kind,
the filter (segmenter file, masks file or none) and the filter's counts.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, Literal, Sequence

import numpy as np

from ..sequence.records import Box3D
from ..store.labels import Label, LabelSet
from .proposals import Proposal, SequenceProposals
from .voting import Vote, weight

LABEL_SET_NAME = "pseudo"
FutureKind = Literal["detections", "forecasts"]
STAT_KEYS = ("proposals", "accepted", "zero_weighted", "skipped", "unfiltered")


def _label(p: Proposal, w: float, future: FutureKind) -> Label:
    if future == "detections":
        xy, valid = p.future, p.future_valid
    else:
        xy, valid = p.forecast, np.ones(len(p.forecast), bool)
    xy = np.where(valid[:, None], xy, 0.0)
    box = Box3D(p.track_id, p.label, p.center, p.size, p.yaw, p.velocity, visibility=1.0, weight=w)
    return Label(box, score=min(max(float(p.score), 0.0), 1.0),
                 future=tuple((float(x), float(y)) for x, y in xy), future_valid=tuple(bool(v) for v in valid))


def pseudo_label_set(sp: SequenceProposals, votes: Sequence[Sequence[Vote]] | None, future: FutureKind,
                     producer: dict[str, Any], name: str = LABEL_SET_NAME) -> LabelSet:
    """votes: per keyframe, one per proposal (from voting.filter_sequence); None = not filtered."""
    frames = {}
    for k, frame in enumerate(sp.frames):
        fv = votes[k] if votes is not None else [None] * len(frame.proposals)
        frames[frame.timestamp_ns] = tuple(_label(p, weight(v) if v is not None else 1.0, future)
                                           for p, v in zip(frame.proposals, fv))
    stats = filter_stats(sp, votes)
    return LabelSet(sequence_id=sp.sequence_id, name=name, classes=sp.classes,
                    producer={**producer, "filter_stats": stats}, keyframes=frames)


def filter_stats(sp: SequenceProposals, votes: Sequence[Sequence[Vote]] | None) -> dict[str, dict[str, int]]:
    """Per class: proposals, accepted, zero_weighted, skipped (filtered) or unfiltered (no filter)."""
    out = {c: dict.fromkeys(STAT_KEYS, 0) for c in sp.classes}
    for k, frame in enumerate(sp.frames):
        for i, p in enumerate(frame.proposals):
            s = out[p.label]
            s["proposals"] += 1
            if votes is None:
                s["unfiltered"] += 1
            else:
                s[{"accepted": "accepted", "zero": "zero_weighted", "skipped": "skipped"}[votes[k][i].decision]] += 1
    return out


def add_stats(total: dict[str, dict[str, int]], more: dict[str, dict[str, int]]) -> dict[str, dict[str, int]]:
    out = {c: Counter(v) for c, v in total.items()}
    for c, v in more.items():
        out.setdefault(c, Counter()).update(v)
    return {c: {k: int(v.get(k, 0)) for k in STAT_KEYS} for c, v in out.items()}
