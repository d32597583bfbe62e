"""The replay buffer: its entries, its manifest file, and the labels its sequences carry into a step.

An entry is one sequence kept for one class, with its selection score and what its labels are: the
classes its own annotations are trusted for (`gt_classes`, the classes of the step it came from) and,
if it came from an incremental step, the label set of filtered pseudo-labels for the older classes.

Manifest (`edge_omen.replay_buffer`, version 1; paths relative to the manifest's folder when inside it):
    {"format": "edge_omen.replay_buffer", "version": 1, "classes": [...], "strategy": "variance",
     "size": 30, "model": "...", "entries": [{"sequence": "...", "sequence_id": "...", "class": "car",
     "score": 12.5, "gt_classes": ["car"], "labels": "labels/<id>/pseudo.v1.json" | null}]}
The first buffer (delivered with the base model) may simply be a folder of sequences: their own
annotations are then trusted for the classes each declares (`annotated_classes`).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Sequence

from ..durable import atomic_write_json
from ..errors import BadInput, InputMissing
from ..sequence.find import find_sequences
from ..sequence.reader import SequenceReader
from ..sequence.records import SequenceMeta
from ..store.labels import read_label_set
from ..train.data import ExtraLabels, LabelSource

FORMAT = "edge_omen.replay_buffer"
VERSION = 1


@dataclass(frozen=True)
class BufferEntry:
    sequence: Path  # the sequence file (on the vehicle: its place in the store)
    sequence_id: str
    cls: str  # the class it was chosen for
    score: float  # its score for that class under the selection strategy
    gt_classes: tuple[str, ...]  # its annotations are ground truth for these classes
    labels: Path | None = None  # its label set of pseudo-labels for older classes, if any
    origin: Literal["new", "replay"] = "replay"  # a sequence of the step that chose it, or an older one

    def to_json(self, base: Path | None = None) -> dict[str, Any]:
        return {"sequence": _rel(self.sequence, base), "sequence_id": self.sequence_id, "class": self.cls,
                "score": self.score if math.isfinite(self.score) else None, "gt_classes": list(self.gt_classes),
                "labels": None if self.labels is None else _rel(self.labels, base), "origin": self.origin}


def entry_from_json(e: dict[str, Any], base: Path | None) -> BufferEntry:
    """One manifest entry; relative paths are taken from `base`."""
    def path(s: str) -> Path:
        return Path(s) if base is None else base / s

    origin = str(e.get("origin", "replay"))
    if origin not in ("new", "replay"):
        raise ValueError(f"origin {origin!r}")
    return BufferEntry(path(e["sequence"]), str(e["sequence_id"]), str(e["class"]),
                       float("nan") if e.get("score") is None else float(e["score"]),
                       tuple(str(c) for c in e["gt_classes"]), None if e.get("labels") is None else path(e["labels"]),
                       origin)  # type: ignore[arg-type]


def _rel(p: Path, base: Path | None) -> str:
    if base is not None:
        try:
            return str(Path(os.path.abspath(p)).relative_to(os.path.abspath(base)))
        except ValueError:
            pass
    return str(p)


def write_manifest(path: Path, entries: Sequence[BufferEntry], **info: Any) -> None:
    doc = {"format": FORMAT, "version": VERSION, **info,
           "entries": [e.to_json(path.parent) for e in entries]}
    atomic_write_json(path, doc)


def read_manifest(path: Path) -> list[BufferEntry]:
    if not path.is_file():
        raise InputMissing(path, "replay buffer manifest")
    try:
        doc = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise BadInput(f"{path} is not valid JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise BadInput(f"{path} is not a replay buffer manifest ({FORMAT})")
    if doc.get("version") != VERSION:
        raise BadInput(f"{path}: buffer manifest version {doc.get('version')} (this build reads {VERSION})")
    out = []
    try:
        for e in doc["entries"]:
            out.append(entry_from_json(e, path.parent))
    except (KeyError, TypeError, ValueError) as e:
        raise BadInput(f"{path}: malformed buffer entry: {e!r}") from None
    return out


def read_buffer(source: Path | Sequence[Path] | None) -> list[BufferEntry]:
    """A manifest file, or sequence folders/files (annotations only), or None (an empty buffer)."""
    if source is None:
        return []
    items = [source] if isinstance(source, Path) else list(source)
    if len(items) == 1 and items[0].is_file() and items[0].suffix == ".json":
        return read_manifest(items[0])
    out = []
    for p in find_sequences(items):
        meta = SequenceReader(p).meta
        out.append(BufferEntry(p, meta.sequence_id, meta.annotated_classes[0] if meta.annotated_classes else "",
                               float("nan"), tuple(meta.annotated_classes), None))
    return out


def buffer_label_source(entries: Sequence[BufferEntry], classes: Sequence[str]) -> LabelSource:
    """What each buffer sequence trains with: its annotations for its `gt_classes`, plus its label set."""
    by_path = {Path(os.path.abspath(e.sequence)): e for e in entries}
    cache: dict[Path, Any] = {}

    def source(path: Path, meta: SequenceMeta) -> ExtraLabels | None:
        e = by_path.get(Path(os.path.abspath(path)))
        if e is None:
            return None
        drop = tuple(c for c in classes if c not in e.gt_classes)
        if e.labels is None:
            return ExtraLabels(keyframes={}, replace_classes=drop)
        if e.labels not in cache:
            ls = read_label_set(e.labels)
            if ls.sequence_id != meta.sequence_id:
                raise BadInput(f"{e.labels} labels sequence {ls.sequence_id}, not {meta.sequence_id}")
            cache[e.labels] = ls.keyframes
        return ExtraLabels(keyframes=cache[e.labels], replace_classes=drop)

    return source
