"""The pseudo-label threshold from the old model's own scores (ours; method.md fixes θ = 0.3).

An absolute θ assumes a model whose scores mean what they say. A model trained for minutes on a CPU
scores its classes low: the shipped base car model proposes 4.8 % of the cars of a new drive at θ = 0.3,
and the model one step makes scores its cars at most 0.24, so from the second step on nothing passes θ at
all and every pseudo-label method trains like plain fine-tuning (docs/continual.md, docs/results.md).
The vehicle has what it needs to calibrate: the replay buffer holds sequences labelled for the old
classes. Per old class, the old model runs over them and θ_c is the score at which its detections best
trade precision against recall (the largest F1, a detection matching a labelled object of its class
within 2 m, greedy by score, as the filter's quality is measured in quality.py). A class the buffer has
no labelled object of keeps the fixed θ.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..model.inference import Tracker
from ..model.sparse_drive import SparseDrive
from ..sequence.reader import SequenceReader
from ..train.data import DEFAULT_MIN_VISIBILITY, LabelSource, build_index
from .quality import MATCH_M, greedy_match


@dataclass(frozen=True)
class ClassThreshold:
    """What calibration chose for one class, and what it saw."""

    label: str
    theta: float
    calibrated: bool  # False: no labelled object (or no match) in the data, theta is the fixed fallback
    precision: float | None  # of the detections above theta, on the calibration data
    recall: float | None
    f1: float | None
    detections: int  # above theta
    objects: int  # labelled object-keyframes within the model's range

    def to_json(self) -> dict[str, object]:
        return asdict(self)


@dataclass
class ScoreCurve:
    """Every detection of one class on the calibration data: its score and whether it took an object."""

    scores: list[float]
    hits: list[bool]
    objects: int = 0


def score_curves(model: SparseDrive, sequences: Sequence[Path], labels_of: LabelSource | None,
                 classes: Sequence[str], on_keyframe: Callable[[], None] | None = None,
                 match_m: float = MATCH_M) -> dict[str, ScoreCurve]:
    """The model over each sequence in time order (its bank tracking, as when it pseudo-labels), every
    detection above the tracker's floor matched against the sequence's labels of `classes` within the
    model's range. As in training, a label of weight 0 (hidden: DEFAULT_MIN_VISIBILITY, or a pseudo-label
    the filter did not confirm) is neither an object to find nor a false positive to the detection on it."""
    curves = {c: ScoreCurve([], []) for c in classes}
    reach = model.cfg.max_range_m
    for path in sequences:
        index = build_index(Path(path), classes, labels_of, DEFAULT_MIN_VISIBILITY)
        labels = dict(zip(index.timestamps_ns, index.labels))
        reader = SequenceReader(path)
        tracker = Tracker(model, tuple(reader.meta.cameras), min_score=model.cfg.track_threshold)
        for kf in reader.keyframes(with_gt=False):
            preds, _ = tracker.step(kf, str(path))
            found = [(p.label, p.center[0], p.center[1], p.score) for p in preds
                     if p.label in curves and math.hypot(p.center[0], p.center[1]) <= reach]
            near = [lab.box for lab in labels.get(kf.timestamp_ns, ())
                    if math.hypot(lab.box.center[0], lab.box.center[1]) <= reach]
            truth = [(b.label, b.center[0], b.center[1]) for b in near]
            for (label, _, _, score), j in zip(found, greedy_match(found, truth, match_m)):
                if j >= 0 and near[j].weight <= 0:
                    continue
                curves[label].scores.append(score)
                curves[label].hits.append(j >= 0)
            for b in near:
                curves[b.label].objects += b.weight > 0
            if on_keyframe:
                on_keyframe()
    return curves


def best_threshold(label: str, curve: ScoreCurve, fallback: float, floor: float) -> ClassThreshold:
    """The θ whose kept detections (score > θ) have the largest F1; ties go to the higher θ."""
    if curve.objects == 0 or not any(curve.hits):
        return ClassThreshold(label, fallback, False, None, None, None, 0, curve.objects)
    order = np.argsort(-np.asarray(curve.scores), kind="stable")
    scores = np.asarray(curve.scores)[order]
    hits = np.cumsum(np.asarray(curve.hits)[order])  # true positives among the k best, k = 1..n
    kept = np.arange(1, len(scores) + 1)
    precision, recall = hits / kept, hits / curve.objects
    f1 = np.where(hits > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0.0)
    distinct = np.append(scores[1:] < scores[:-1], True)  # a cut only between different scores
    k = int(np.argmax(np.where(distinct, f1, -1.0)))
    below = float(scores[k + 1]) if k + 1 < len(scores) else floor
    theta = max(floor, (float(scores[k]) + below) / 2)
    return ClassThreshold(label, theta, True, round(float(precision[k]), 4), round(float(recall[k]), 4),
                          round(float(f1[k]), 4), k + 1, curve.objects)


def calibrate(model: SparseDrive, sequences: Sequence[Path], labels_of: LabelSource | None, classes: Sequence[str],
              fallback: float, on_keyframe: Callable[[], None] | None = None) -> dict[str, ClassThreshold]:
    """θ per class from labelled sequences (the replay buffer); `fallback` for a class they cannot tell."""
    curves = score_curves(model, sequences, labels_of, classes, on_keyframe)
    floor = model.cfg.track_threshold
    return {c: best_threshold(c, curves[c], fallback, floor) for c in classes}


def thresholds(choices: Mapping[str, ClassThreshold]) -> dict[str, float]:
    return {c: t.theta for c, t in choices.items()}
