"""Mask precision and recall per class at IoU 0.5 on sequences whose instance masks are known.

Per camera image and class, predictions (best first) are matched greedily to the not yet matched
ground-truth instance of that class with the highest mask IoU; IoU >= 0.5 is a match. Ground-truth
instances with fewer than `min_pixels` visible pixels are too small to ask of any segmenter: they
are not counted as misses, and a prediction that matches one is neither a hit nor a false positive
(COCO's "ignore" rule); their recall is reported separately. A false positive that overlaps an
instance of another class at IoU >= 0.5 is also counted as a confusion.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import BadInput
from .instance import Instance
from .segmenter import Segmenter

IOU_MATCH = 0.5
MIN_PIXELS = 30  # ground-truth instances smaller than this (visible pixels, camera resolution) are ignored


@dataclass
class ClassStats:
    tp: int = 0
    fp: int = 0
    fn: int = 0
    confused: int = 0  # false positives that are another class's object
    small: int = 0  # ignored small instances
    small_found: int = 0

    @property
    def precision(self) -> float | None:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else None

    @property
    def recall(self) -> float | None:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else None

    def to_dict(self) -> dict[str, object]:
        r = asdict(self)
        r["instances"] = self.tp + self.fn
        r["precision"] = None if self.precision is None else round(self.precision, 4)
        r["recall"] = None if self.recall is None else round(self.recall, 4)
        r["small_recall"] = round(self.small_found / self.small, 4) if self.small else None
        return r


def evaluate(seg: Segmenter, paths: list[Path], classes: tuple[str, ...] | None = None, every: int = 1,
             min_pixels: int = MIN_PIXELS, log: Callable[[str], None] | None = None) -> dict[str, object]:
    from ..sequence.reader import SequenceReader

    classes = tuple(classes or seg.vocabulary)
    stats = {c: ClassStats() for c in classes}
    keyframes = images = 0
    seconds = 0.0
    for path in paths:
        for kf in SequenceReader(path).keyframes():
            if kf.index % every:
                continue
            if not kf.gt_masks or kf.gt_boxes is None:
                raise BadInput(f"{path}: keyframe {kf.index} has no ground-truth masks to evaluate against")
            label = {b.track_id: b.label for b in kf.gt_boxes}
            try:
                cams = {cam: kf.image(cam) for cam in kf.images}
            except ValueError as e:  # an undecodable JPEG
                raise BadInput(f"{path}: {e}") from None
            t0 = time.perf_counter()
            result = seg.segment(cams, classes)
            seconds += time.perf_counter() - t0
            for cam, preds in result.items():
                _score_image(kf.mask(cam), label, preds, classes, stats, min_pixels)
            keyframes += 1
            images += len(cams)
        if log:
            log(f"{path.name}: {keyframes} keyframes so far")
    total = ClassStats()
    for s in stats.values():
        for k in asdict(total):
            setattr(total, k, getattr(total, k) + getattr(s, k))
    return {"classes": {c: s.to_dict() for c, s in stats.items()}, "all": total.to_dict(), "keyframes": keyframes,
            "images": images, "iou": IOU_MATCH, "min_pixels": min_pixels,
            "ms_per_keyframe": round(1000 * seconds / max(keyframes, 1), 1)}


def _score_image(ids: np.ndarray, label: dict[int, str], preds: list[Instance], classes: tuple[str, ...],
                 stats: dict[str, ClassStats], min_pixels: int) -> None:
    gts: dict[str, list[tuple[np.ndarray, bool]]] = {c: [] for c in classes}  # class -> (mask, evaluated)
    everything: list[tuple[str, np.ndarray]] = []
    for i in np.unique(ids):
        c = label.get(int(i))
        if i == 0 or c is None:
            continue
        mask = ids == i
        everything.append((c, mask))
        if c in gts:
            gts[c].append((mask, int(mask.sum()) >= min_pixels))
    for c in classes:
        s = stats[c]
        pool = gts[c]
        matched = [False] * len(pool)
        for p in sorted((p for p in preds if p.label == c), key=lambda p: -p.score):
            pm = p.mask
            ious = [(-1.0 if matched[j] else _iou(pm, g)) for j, (g, _) in enumerate(pool)]
            j = int(np.argmax(ious)) if ious else -1
            if j >= 0 and ious[j] >= IOU_MATCH:
                matched[j] = True
                if pool[j][1]:
                    s.tp += 1
                else:
                    s.small_found += 1
            else:
                s.fp += 1
                if any(oc != c and _iou(pm, g) >= IOU_MATCH for oc, g in everything):
                    s.confused += 1
        for (g, evaluated), m in zip(pool, matched):
            if evaluated and not m:
                s.fn += 1
            if not evaluated:
                s.small += 1


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.count_nonzero(a & b)
    return inter / (np.count_nonzero(a) + np.count_nonzero(b) - inter) if inter else 0.0
