"""Pseudo-label proposals for the old classes (method.md §1): the previous model over a new sequence.

The model runs over every keyframe in time order (its instance bank tracks, so track ids are stable);
detections scoring above theta are proposals (one θ for every old class, or one per class: calibration.py).
Each proposal carries two candidate futures:

* `future`: the detected centres of the *same track id* at t+1..t+T (only keyframes where that track is
  again a proposal, i.e. above theta: **ours**), moved from that keyframe's ego frame into the ego frame
  at t with the recorded poses, T_{tau->t} = inv(pose_t) @ pose_tau. Steps without such a detection
  are invalid (`future_valid` False) and masked in the loss (**ours**; the paper is silent).
* `forecast`: the old model's own best mode (the "pseudo-labeling" baseline without the dagger).

The keypoints of each detection (the ones its last decoder layer sampled with) go along for the
segmenter filter. Proposals are saved per sequence as an `.npz` in the step's work directory.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..durable import atomic_write
from ..errors import BadInput
from ..model.inference import Tracker
from ..model.sparse_drive import SparseDrive
from ..prediction import Prediction
from ..sequence.reader import SequenceReader
from ..train.data import KEYFRAME_PERIOD_S, TIME_TOLERANCE_S

FORMAT = "edge_omen.proposals"
VERSION = 1


@dataclass(frozen=True)
class Proposal:
    """One old-class detection above theta at one keyframe, in that keyframe's ego frame."""

    track_id: int
    label: str
    score: float
    center: tuple[float, float, float]
    size: tuple[float, float, float]  # length, width, height
    yaw: float
    velocity: tuple[float, float]
    keypoints: np.ndarray  # (N_K, 3) the detector's sampling points of this box
    forecast: np.ndarray  # (T, 2) absolute xy: the old model's highest-scoring mode
    future: np.ndarray  # (T, 2) absolute xy: the same track's later detections (0 where invalid)
    future_valid: np.ndarray  # (T,) bool


@dataclass(frozen=True)
class FrameProposals:
    index: int  # keyframe number in the file
    timestamp_ns: int
    ego_pose: np.ndarray  # (4, 4) base_link in map
    proposals: tuple[Proposal, ...]  # descending score


@dataclass(frozen=True)
class SequenceProposals:
    sequence_id: str
    classes: tuple[str, ...]  # the old model's classes
    theta: dict[str, float]  # per class: the score a proposal had to exceed
    frames: tuple[FrameProposals, ...]

    @property
    def count(self) -> int:
        return sum(len(f.proposals) for f in self.frames)


def _from_prediction(p: Prediction, steps: int) -> Proposal:
    forecast = p.modes[0] if len(p.modes) else np.zeros((steps, 2), np.float32)  # modes: best first
    return Proposal(p.track_id, p.label, p.score, tuple(p.center), tuple(p.size), p.yaw, tuple(p.velocity),
                    np.asarray(p.keypoints, np.float32), np.asarray(forecast, np.float32)[:steps],
                    np.zeros((steps, 2), np.float32), np.zeros(steps, bool))


def with_future_detections(frames: list[FrameProposals], steps: int) -> list[FrameProposals]:
    """Fill every proposal's `future` from the same track's proposals in the following keyframes."""
    times = np.array([f.timestamp_ns for f in frames], np.float64) / 1e9
    by_track = [{p.track_id: p for p in f.proposals} for f in frames]
    out = []
    for i, frame in enumerate(frames):
        world_to_t = np.linalg.inv(frame.ego_pose)
        later: list[tuple[int, np.ndarray]] = []  # (step, keyframe j) pairs that exist in time
        for s in range(1, steps + 1):
            want = times[i] + s * KEYFRAME_PERIOD_S
            j = int(np.searchsorted(times, want - TIME_TOLERANCE_S))
            if j < len(frames) and abs(times[j] - want) <= TIME_TOLERANCE_S:
                later.append((s, j))
        props = []
        for p in frame.proposals:
            future = np.zeros((steps, 2), np.float32)
            valid = np.zeros(steps, bool)
            for s, j in later:
                q = by_track[j].get(p.track_id)
                if q is None:
                    continue  # not detected above theta then: this step stays masked
                tau_to_t = world_to_t @ frames[j].ego_pose  # T_{tau->t}
                future[s - 1] = (tau_to_t @ np.array([*q.center, 1.0]))[:2]
                valid[s - 1] = True
            props.append(replace(p, future=future, future_valid=valid))
        out.append(replace(frame, proposals=tuple(props)))
    return out


def class_thresholds(theta: float | Mapping[str, float], classes: tuple[str, ...] | list[str]) -> dict[str, float]:
    """One θ for every class, or a mapping that must name each of them; every θ in [0, 1)."""
    out = {c: float(theta) for c in classes} if not isinstance(theta, Mapping) else {c: theta.get(c) for c in classes}
    for c, t in out.items():
        if t is None or not 0.0 <= t < 1.0:
            raise BadInput(f"theta of class {c} must be in [0, 1), got {t}")
    return out  # type: ignore[return-value]


def propose(model: SparseDrive, path: str | os.PathLike[str], theta: float | Mapping[str, float],
            on_keyframe: Callable[[], None] | None = None) -> SequenceProposals:
    """Run the (old) model over one sequence and keep its detections scoring above their class's theta.

    `on_keyframe` is called after each keyframe (progress; it may raise to stop)."""
    thetas = class_thresholds(theta, tuple(model.classes))
    reader = SequenceReader(path)
    steps = model.cfg.future_steps
    tracker = Tracker(model, tuple(reader.meta.cameras), min_score=max(min(thetas.values()), model.cfg.track_threshold))
    frames = []
    for kf in reader.keyframes(with_gt=False):
        preds, _ = tracker.step(kf, str(path))
        keep = tuple(_from_prediction(p, steps) for p in preds if p.score > thetas[p.label])  # preds: best first
        frames.append(FrameProposals(kf.index, kf.timestamp_ns, kf.ego_pose.matrix(), keep))
        if on_keyframe:
            on_keyframe()
    if not frames:
        raise BadInput(f"{path} has no keyframes")
    return SequenceProposals(reader.meta.sequence_id, tuple(model.classes), thetas,
                             tuple(with_future_detections(frames, steps)))


# --- the work-directory file ------------------------------------------------------------------------

def save(sp: SequenceProposals, path: Path, keypoints: int, steps: int) -> None:
    """Write atomically as one `.npz` (plain arrays only; loads with allow_pickle=False)."""
    props = [(k, p) for k, f in enumerate(sp.frames) for p in f.proposals]
    cls = {c: i for i, c in enumerate(sp.classes)}

    def stack(get: Callable[[Proposal], object], shape: tuple[int, ...], dtype: type) -> np.ndarray:
        return np.array([get(p) for _, p in props], dtype).reshape((len(props), *shape))

    arrays = {
        "format": np.array(FORMAT), "version": np.array(VERSION), "sequence_id": np.array(sp.sequence_id),
        "classes": np.array(sp.classes, dtype=str), "theta": np.array([sp.theta[c] for c in sp.classes], np.float64),
        "frame_index": np.array([f.index for f in sp.frames], np.int64),
        "frame_timestamp_ns": np.array([f.timestamp_ns for f in sp.frames], np.int64),
        "frame_pose": np.array([f.ego_pose for f in sp.frames], np.float64).reshape(-1, 4, 4),
        "frame": np.array([k for k, _ in props], np.int64),
        "track_id": stack(lambda p: p.track_id, (), np.int64),
        "label": stack(lambda p: cls[p.label], (), np.int64),
        "score": stack(lambda p: p.score, (), np.float64),
        "center": stack(lambda p: p.center, (3,), np.float64),
        "size": stack(lambda p: p.size, (3,), np.float64),
        "yaw": stack(lambda p: p.yaw, (), np.float64),
        "velocity": stack(lambda p: p.velocity, (2,), np.float64),
        "keypoints": stack(lambda p: p.keypoints, (keypoints, 3), np.float32),
        "forecast": stack(lambda p: p.forecast, (steps, 2), np.float32),
        "future": stack(lambda p: p.future, (steps, 2), np.float32),
        "future_valid": stack(lambda p: p.future_valid, (steps,), bool),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write(path, buf.getvalue())


def load(path: Path) -> SequenceProposals:
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise BadInput(f"{path} is not a readable proposals file: {e}") from None
    if str(a.get("format", "")) != FORMAT or int(a.get("version", -1)) != VERSION:
        raise BadInput(f"{path} is not an {FORMAT} v{VERSION} file")
    try:
        classes = tuple(str(c) for c in a["classes"])
        per_frame: list[list[Proposal]] = [[] for _ in a["frame_index"]]
        for i, k in enumerate(a["frame"]):
            per_frame[int(k)].append(Proposal(
                int(a["track_id"][i]), classes[int(a["label"][i])], float(a["score"][i]),
                tuple(float(v) for v in a["center"][i]), tuple(float(v) for v in a["size"][i]),  # type: ignore[arg-type]
                float(a["yaw"][i]), tuple(float(v) for v in a["velocity"][i]),  # type: ignore[arg-type]
                a["keypoints"][i], a["forecast"][i], a["future"][i], a["future_valid"][i]))
        frames = tuple(FrameProposals(int(a["frame_index"][k]), int(a["frame_timestamp_ns"][k]), a["frame_pose"][k],
                                      tuple(per_frame[k])) for k in range(len(per_frame)))
        theta = np.broadcast_to(a["theta"], (len(classes),))  # files before per-class θ hold one scalar
        return SequenceProposals(str(a["sequence_id"]), classes, {c: float(t) for c, t in zip(classes, theta)}, frames)
    except (KeyError, IndexError, ValueError) as e:
        raise BadInput(f"{path}: malformed proposals file: {e!r}") from None
