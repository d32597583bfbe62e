"""A model over a set of sequences -> predictions -> every metric (edge_omen.metrics).

    report = evaluate_model(model, paths, classes=["car"])
    report.summary()["car"]["AP"], report.summary()["car"]["mAP_f"]
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Iterable

from ..prediction import Prediction
from ..model.inference import DEFAULT_MAX_DETECTIONS, DEFAULT_MIN_SCORE, predict_sequence
from ..model.sparse_drive import SparseDrive
from ..sequence.reader import SequenceReader

Predictions = dict[str, dict[int, list[Prediction]]]  # sequence id -> keyframe timestamp_ns -> detections


def predict_sequences(model: SparseDrive, paths: Iterable[str | os.PathLike[str]],
                      min_score: float = DEFAULT_MIN_SCORE, max_detections: int = DEFAULT_MAX_DETECTIONS,
                      on_keyframe: Callable[[], None] | None = None, nms_radius_m: float | None = None) -> Predictions:
    out: Predictions = {}
    for path in paths:
        seq_id = SequenceReader(path).meta.sequence_id
        frames = out.setdefault(seq_id, {})
        for kf, preds in predict_sequence(model, path, min_score, max_detections, nms_radius_m):
            frames[kf.timestamp_ns] = preds
            if on_keyframe:
                on_keyframe()
    return out


def evaluate_model(model: SparseDrive, paths: list[Path], classes: list[str] | None = None,
                   min_score: float = DEFAULT_MIN_SCORE, predictions: Predictions | None = None,
                   on_keyframe: Callable[[], None] | None = None, nms_radius_m: float | None = None) -> Any:
    """-> edge_omen.metrics EvaluationReport over `paths` for `classes` (default: the model's)."""
    from ..metrics.evaluate import evaluate_sequences

    if predictions is None:
        predictions = predict_sequences(model, paths, min_score, on_keyframe=on_keyframe, nms_radius_m=nms_radius_m)
    return evaluate_sequences(paths, predictions, classes=classes or model.classes)
