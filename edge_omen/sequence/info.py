"""A summary of one sequence file: what `edge-omen seq info` prints."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import Any

from . import format as fmt
from .reader import SequenceReader


def sequence_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    reader = SequenceReader(path)
    meta = reader.meta
    counts: Counter[str] = Counter()
    schemas: dict[str, str] = {}
    labels: Counter[str] = Counter()
    tracks: dict[str, set[int]] = {}
    first = last = None
    keyframes = 0
    for m in reader.messages():
        counts[m.topic] += 1
        schemas[m.topic] = m.schema
        first = m.log_time_ns if first is None else min(first, m.log_time_ns)
        last = m.log_time_ns if last is None else max(last, m.log_time_ns)
        if m.topic == "/keyframe":
            keyframes += 1
        elif m.topic == "/annotations":
            for b in fmt.decode_boxes(m.data)[1]:
                labels[b.label] += 1
                tracks.setdefault(b.label, set()).add(b.track_id)
    state = reader.scan_state
    assert state is not None
    return {
        "path": str(Path(path)),
        "bytes": state.file_size,
        "complete": state.complete,
        "torn": None if state.complete else {"bytes_lost": state.bytes_lost, "torn_record": state.torn_record,
                                             "problem": state.tail_problem},
        "format_version": meta.format_version,
        "sequence_id": meta.sequence_id,
        "source": meta.source,
        "sim_version": meta.sim_version,
        "pose_source": meta.pose_source,
        "cameras": list(meta.cameras),
        "keyframe_hz": meta.keyframe_hz,
        "keyframes": keyframes,
        "start_ns": first,
        "end_ns": last,
        "duration_s": 0.0 if first is None else (last - first) / 1e9,
        "annotated_classes": list(meta.annotated_classes),
        "classes": {k: {"boxes": labels[k], "tracks": len(tracks[k])} for k in sorted(labels)},
        "topics": {t: {"schema": schemas[t], "messages": counts[t]} for t in sorted(counts)},
    }
