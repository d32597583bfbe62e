"""The model's predictions -> nuScenes result files (detection and tracking submissions).

Predictions are edge-omen's (`{sequence_id: {keyframe timestamp_ns: [Prediction, ...]}}`, ego frame of
their keyframe); results are keyed by sample token (exporter.sample_tokens: a sequence's original
nuScenes tokens when it was imported, so the files fit the original dataset as well as an export) and
in the global frame. Every sample of the scenes gets an entry, empty where nothing was predicted: the
devkit refuses result files that skip samples. Classes the devkit does not evaluate (scooter) are left
out and counted.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping, Sequence

from ...errors import BadInput
from ...metrics.evaluate import SequenceFrames, read_sequence
from ...prediction import Prediction
from ...sequence.reader import SequenceReader
from ...sequence.records import Pose, SequenceMeta
from . import frames
from .classes import DEVKIT_NAME, attribute_for
from .exporter import sample_tokens

META = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
Kind = Literal["detection", "tracking"]


@dataclass(frozen=True)
class Scene:
    """A sequence's labels and poses with the sample token of each keyframe."""

    meta: SequenceMeta
    frames: SequenceFrames
    tokens: list[str]


def read_scene(path: str | os.PathLike[str]) -> Scene:
    reader = SequenceReader(path)
    seq = read_sequence(reader)
    return Scene(reader.meta, seq, sample_tokens(reader.meta, seq.timestamps_ns))


@dataclass
class Results:
    detection: dict[str, Any]
    tracking: dict[str, Any]
    left_out: dict[str, int] = field(default_factory=dict)  # class -> predictions the devkit has no name for


def _record(p: Prediction, ego: Pose, token: str, kind: Kind) -> dict[str, Any]:
    rec: dict[str, Any] = {"sample_token": token, **frames.box_to_global(p.center, p.size, p.yaw, ego),
                           "velocity": frames.velocity_to_global(p.velocity, ego)}
    name = DEVKIT_NAME[p.label]
    if kind == "detection":
        rec.update(detection_name=name, detection_score=float(p.score),
                   attribute_name=attribute_for(p.label, math.hypot(*p.velocity)) or "")
    else:
        rec.update(tracking_id=str(p.track_id), tracking_name=name, tracking_score=float(p.score))
    return rec


def results(scenes: Sequence[Scene], predictions: Mapping[str, Mapping[int, Sequence[Prediction]]]) -> Results:
    """Both result files' contents for the scenes' samples."""
    out = Results({"meta": META, "results": {}}, {"meta": META, "results": {}})
    for scene in scenes:
        seq_id = scene.frames.sequence_id
        preds = predictions.get(seq_id, {})
        known = set(scene.frames.timestamps_ns)
        extra = sorted(set(int(t) for t in preds) - known)
        if extra:
            raise BadInput(f"predictions for sequence {seq_id!r} at timestamp_ns {extra[0]}: no such keyframe")
        for t, pose, tok in zip(scene.frames.timestamps_ns, scene.frames.ego_poses, scene.tokens):
            ego = Pose.from_matrix(pose)
            det, trk = [], []
            for p in preds.get(t, ()):
                if p.label not in DEVKIT_NAME:
                    out.left_out[p.label] = out.left_out.get(p.label, 0) + 1
                    continue
                det.append(_record(p, ego, tok, "detection"))
                trk.append(_record(p, ego, tok, "tracking"))
            out.detection["results"][tok] = det
            out.tracking["results"][tok] = trk
    return out
