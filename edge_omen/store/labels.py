"""Label sets: labels made after recording (pseudo-labels, pack labels), kept beside a sequence.

A recording never changes once finished; anything learned about it later is a versioned label-set
file in the store (`labels/<sequence>/<name>.v<version>.json`), written atomically and catalogued.
The dataset view merges the chosen label set over (or instead of) the file's own annotations.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import BadInput, UnsupportedVersion
from ..sequence import format as fmt
from ..sequence.records import Box3D

LABEL_SET_FORMAT = "edge_omen.label_set"
LABEL_SET_VERSION = 1


@dataclass(frozen=True)
class Label:
    """One label: a box (with its loss weight), and optionally what produced it and an explicit future.

    `future` (T, 2) xy in the keyframe's ego frame with `future_valid` (T,) is only set when the future
    does not come from the track itself (e.g. the old model's own forecasts); otherwise the dataset
    derives futures from the same track id in later keyframes.
    """

    box: Box3D
    score: float | None = None
    future: tuple[tuple[float, float], ...] | None = None
    future_valid: tuple[bool, ...] | None = None


@dataclass(frozen=True)
class LabelSet:
    sequence_id: str
    name: str
    classes: tuple[str, ...]  # the classes this set labels; its boxes are exactly of these classes
    producer: dict[str, Any]  # e.g. {"kind": "pseudo", "model": "...", "theta": {"car": 0.3}, "segmenter": "..."}
    keyframes: dict[int, tuple[Label, ...]] = field(default_factory=dict)  # keyframe timestamp_ns -> labels
    version: int = 0  # assigned by the store when written

    @property
    def boxes(self) -> int:
        return sum(len(v) for v in self.keyframes.values())


def to_json(ls: LabelSet) -> dict[str, Any]:
    frames = []
    for t in sorted(ls.keyframes):
        items = []
        for lab in ls.keyframes[t]:
            d = fmt.box_to_json(lab.box)
            if lab.score is not None:
                d["score"] = lab.score
            if lab.future is not None:
                d["future"] = [list(p) for p in lab.future]
                d["future_valid"] = list(lab.future_valid or [True] * len(lab.future))
            items.append(d)
        frames.append({"timestamp_ns": t, "labels": items})
    return {"format": LABEL_SET_FORMAT, "version": LABEL_SET_VERSION, "sequence_id": ls.sequence_id,
            "name": ls.name, "label_set_version": ls.version, "classes": list(ls.classes),
            "producer": ls.producer, "keyframes": frames}


def validate(ls: LabelSet) -> None:
    """Refuse labels that would poison training: non-finite numbers, bad sizes, undeclared classes."""
    for t, labels in ls.keyframes.items():
        for lab in labels:
            problems = lab.box.problems()
            if lab.box.label not in ls.classes:
                problems.append(f"class {lab.box.label!r} not among the set's classes {list(ls.classes)}")
            if lab.score is not None and not (math.isfinite(lab.score) and 0.0 <= lab.score <= 1.0):
                problems.append(f"score {lab.score} outside [0, 1]")
            if lab.future is not None:
                if not all(math.isfinite(v) for p in lab.future for v in p):
                    problems.append("non-finite future")
                if lab.future_valid is not None and len(lab.future_valid) != len(lab.future):
                    problems.append("future_valid length differs from future")
            if problems:
                raise BadInput(f"label set {ls.name} of {ls.sequence_id}, keyframe {t}, track {lab.box.track_id}: "
                               + "; ".join(problems))


def from_json(d: Any, where: object) -> LabelSet:
    if not isinstance(d, dict) or d.get("format") != LABEL_SET_FORMAT:
        raise BadInput(f"{where} is not an edge-omen label set")
    if d.get("version") != LABEL_SET_VERSION:
        raise UnsupportedVersion(f"{where}: label set format version {d.get('version')} is not supported "
                                 f"(this build reads {LABEL_SET_VERSION})")
    try:
        frames: dict[int, tuple[Label, ...]] = {}
        for fr in d["keyframes"]:
            labels = []
            for item in fr["labels"]:
                fut = item.get("future")
                labels.append(Label(box=fmt.box_from_json(item), score=item.get("score"),
                                    future=None if fut is None else tuple((float(x), float(y)) for x, y in fut),
                                    future_valid=None if fut is None else tuple(bool(v) for v in item["future_valid"])))
            frames[int(fr["timestamp_ns"])] = tuple(labels)
        ls = LabelSet(sequence_id=str(d["sequence_id"]), name=str(d["name"]), classes=tuple(d["classes"]),
                      producer=dict(d["producer"]), keyframes=frames, version=int(d["label_set_version"]))
    except (KeyError, TypeError, ValueError) as e:
        raise BadInput(f"{where}: malformed label set: {e!r}") from None
    validate(ls)
    return ls


def read_label_set(path: Path) -> LabelSet:
    try:
        return from_json(json.loads(path.read_text()), path)
    except FileNotFoundError:
        raise BadInput(f"label set file {path} is missing") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise BadInput(f"{path} is not valid JSON: {e}") from None
