"""Training data: clips of consecutive keyframes from sequence files, with everything the losses need.

* Sources: a directory (every `*.mcap` below it, sorted) or an explicit list of files.
* Labels per keyframe = the sequence's annotations, merged with (optionally) extra labels given beside the
  sequence (a label set of pseudo-labels: `LabelSource` / `ExtraLabels`), restricted to the model's classes. A label's weight (Box3D.weight) is
  its loss weight; 0 = matched but no loss.
* Future trajectories: for a label of track k at keyframe i, the centres of the same track at keyframes
  i+1..i+T (same label source), moved from their ego frames into keyframe i's with the recorded poses,
  relative to the label's centre. A step is invalid (masked) where the track is absent, the keyframe is
  missing or the sequence has ended.
* The map, where a sequence has one (`/map`): resampled once into the index, moved into each keyframe's
  ego frame for its clip (sequence/map_points.py); a model that does not read it ignores it.
* Streaming with a bounded cache: per sequence, only a light index (timestamps, poses, labels) is built
  (one pass without images, kept in a small LRU); decoded, resized images live in an LRU bounded in bytes,
  filled by reading a sequence front to back from the first keyframe a clip needs. Memory does not grow
  with the dataset.
"""

from __future__ import annotations

import logging
import math
import os
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Sequence

import numpy as np
import torch

from ..errors import BadInput
from ..model.box import encode_boxes
from ..model.inputs import keyframe_arrays
from ..sequence.map_points import lane_points, pad_points, points_in_ego
from ..model.losses import Targets
from ..model.sparse_drive import FrameInput
from ..sequence.reader import SequenceReader
from ..sequence.find import find_sequences
from ..sequence.records import Box3D, SequenceMeta

log = logging.getLogger("edge_omen.train")

KEYFRAME_PERIOD_S = 0.5  # the future steps are 0.5 s apart (2 Hz, as nuScenes)
TIME_TOLERANCE_S = 0.1  # a keyframe further than this from where a future step should be counts as missing
DEFAULT_MIN_VISIBILITY = 0.01  # below: weight 0 (the simulator annotates fully occluded objects too)
ANNOTATION, LABEL_SET = "a", "p"  # label sources: their track ids live in separate name spaces


@dataclass(frozen=True)
class ExtraLabels:
    """Labels to merge into one sequence's annotations (e.g. a label set of pseudo-labels).

    keyframes: keyframe timestamp_ns -> labels, each a Box3D or a Label-like record with `.box` (a Box3D,
    whose weight is the loss weight) and optionally `.future` ((T, 2) absolute xy in that keyframe's ego
    frame) with `.future_valid` ((T,) bools), for labels whose future does not come from their own track
    (e.g. an old model's forecasts). replace_classes: annotations of these classes are dropped first
    (merge "instead of"); empty = plain union ("over").
    """

    keyframes: Mapping[int, Sequence[Any]]
    replace_classes: tuple[str, ...] = ()


# Given a sequence, a label source returns the labels to merge into it, or None. The label-set file
# format is the store's (edge_omen.store.labels); this hook only needs records as described above.
LabelSource = Callable[[Path, SequenceMeta], ExtraLabels | None]


class _Label(NamedTuple):
    source: str  # ANNOTATION or LABEL_SET: track ids of different sources never join
    box: Box3D
    future: np.ndarray | None  # (T, 2) explicit absolute future in the keyframe's ego frame, or None
    future_valid: np.ndarray | None  # (T,) bool


@dataclass
class SequenceIndex:
    """Everything about a sequence except its images."""

    path: Path
    meta: SequenceMeta
    keyframe_index: list[int]  # the file's keyframe numbers, in order
    timestamps_ns: list[int]
    timestamps_s: np.ndarray  # (n,) float64
    poses: np.ndarray  # (n, 4, 4) base_link in map
    labels: list[list[_Label]]  # per keyframe, already merged and restricted to the classes
    maps: list[np.ndarray | None] = field(default_factory=list)  # per keyframe: its map's points (map frame)

    def __len__(self) -> int:
        return len(self.timestamps_s)


def build_index(path: Path, classes: Sequence[str], label_source: LabelSource | None = None,
                min_visibility: float = 0.0) -> SequenceIndex:
    """One pass without images. Labels less visible than `min_visibility` (e.g. fully occluded) get weight 0:
    they still claim a prediction in the matching, so the tracker is not punished for carrying them."""
    reader = SequenceReader(path)
    extra = label_source(path, reader.meta) if label_source else None
    wanted = set(classes)
    kf_index, times, poses, labels = [], [], [], []
    maps: list[np.ndarray | None] = []
    invalid: list[str] = []  # labels with a non-finite number or a non-positive size: never trained on
    for kf in reader.keyframes(with_images=False, with_gt=False):
        kf_index.append(kf.index)
        times.append(kf.timestamp_ns)
        poses.append(kf.ego_pose.matrix())
        maps.append(None if kf.lane_map is None else lane_points(kf.lane_map))
        frame = [_Label(ANNOTATION, b, None, None) for b in (kf.boxes or ())
                 if not (extra and b.label in extra.replace_classes)]
        for item in (extra.keyframes.get(kf.timestamp_ns) or ()) if extra else ():
            frame.append(_as_label(item, f"{path} keyframe {kf.index}"))
        kept = []
        for lab in frame:
            if lab.box.label not in wanted:
                continue
            problems = lab.box.problems()
            if problems:
                invalid.append(f"keyframe {kf.index} track {lab.box.track_id}: {'; '.join(problems)}")
            else:
                kept.append(lab if lab.box.visibility >= min_visibility
                            else lab._replace(box=replace(lab.box, weight=0.0)))
        labels.append(kept)
    if not times:
        raise BadInput(f"{path} has no keyframes")
    reader.warn_if_torn(len(times))
    if invalid:
        log.warning("event=invalid_labels_dropped path=%s count=%d first=%r", path, len(invalid), invalid[0])
    return SequenceIndex(path, reader.meta, kf_index, times, np.asarray(times, np.float64) / 1e9, np.stack(poses), labels,
                         maps)


def _as_label(item: Any, where: str) -> _Label:
    if isinstance(item, Box3D):
        return _Label(LABEL_SET, item, None, None)
    box = getattr(item, "box", None)
    if not isinstance(box, Box3D):
        raise BadInput(f"{where}: extra label {item!r} is neither a Box3D nor has a .box")
    fut = getattr(item, "future", None)
    if fut is None:
        return _Label(LABEL_SET, box, None, None)
    fut = np.asarray(fut, np.float64).reshape(-1, 2)
    valid = getattr(item, "future_valid", None)
    valid = np.ones(len(fut), bool) if valid is None else np.asarray(valid, bool).reshape(-1)
    if len(valid) != len(fut) or not np.isfinite(fut).all():
        raise BadInput(f"{where}: extra label of track {box.track_id} has a malformed future")
    return _Label(LABEL_SET, box, fut, valid)


def frame_targets(index: SequenceIndex, i: int, classes: Sequence[str], steps: int, max_range: float) -> Targets:
    """Targets of keyframe i: encoded boxes, class indices, weights, masked futures in keyframe i's frame."""
    labels = [lab for lab in index.labels[i] if math.hypot(lab.box.center[0], lab.box.center[1]) <= max_range]
    if not labels:
        return Targets.empty(steps)
    class_idx = {c: k for k, c in enumerate(classes)}
    boxes = [lab.box for lab in labels]
    center = np.array([b.center for b in boxes], np.float64)  # (M, 3)
    future = np.zeros((len(boxes), steps, 2), np.float32)
    valid = np.zeros((len(boxes), steps), bool)
    world_to_i = np.linalg.inv(index.poses[i])
    rows = {}
    for m, lab in enumerate(labels):
        if lab.future is None:
            rows[(lab.source, lab.box.track_id)] = m
        else:  # an explicit future, e.g. an old model's forecast
            n = min(steps, len(lab.future))
            future[m, :n] = lab.future[:n] - center[m, :2]
            valid[m, :n] = lab.future_valid[:n]
    for s in range(1, steps + 1):
        j = i + s
        if j >= len(index) or abs(index.timestamps_s[j] - index.timestamps_s[i] - s * KEYFRAME_PERIOD_S) > TIME_TOLERANCE_S:
            continue  # missing keyframe: this step stays invalid for every label
        j_to_i = world_to_i @ index.poses[j]
        for lab in index.labels[j]:
            m = rows.get((lab.source, lab.box.track_id))
            if m is None:
                continue
            p = j_to_i[:3, :3] @ np.asarray(lab.box.center) + j_to_i[:3, 3]
            future[m, s - 1] = p[:2] - center[m, :2]
            valid[m, s - 1] = True
    enc = encode_boxes(center, np.array([b.size for b in boxes]), np.array([b.yaw for b in boxes]),
                       np.array([b.velocity for b in boxes]))
    return Targets(
        boxes=torch.from_numpy(enc),
        labels=torch.tensor([class_idx[b.label] for b in boxes], dtype=torch.long),
        weights=torch.tensor([b.weight for b in boxes], dtype=torch.float32),
        future=torch.from_numpy(future),
        future_valid=torch.from_numpy(valid),
        track_id=torch.tensor([b.track_id for b in boxes], dtype=torch.long),
        from_annotation=torch.tensor([lab.source == ANNOTATION for lab in labels], dtype=torch.bool),
    )


@dataclass
class Clip:
    """L consecutive keyframes of one sequence, ready for the model."""

    sequence: int  # index into ClipDataset.sequences
    start: int
    images: np.ndarray  # (L, N_cam, 3, H, W) uint8
    lidar2img: np.ndarray  # (L, N_cam, 4, 4) float32
    timestamps_s: np.ndarray  # (L,) float64
    poses: np.ndarray  # (L, 4, 4) float64
    targets: list[Targets]  # (L)
    map_points: list[np.ndarray | None] = field(default_factory=list)  # (L) each (q, 5) ego frame, or None


class _LRU:
    """A dict bounded by the total size of its values (bytes for arrays, 1 for anything else)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.size = 0
        self.items: OrderedDict[object, tuple[object, int]] = OrderedDict()

    def get(self, key: object) -> object | None:
        if key not in self.items:
            return None
        self.items.move_to_end(key)
        return self.items[key][0]

    def put(self, key: object, value: object, size: int) -> None:
        if key in self.items:
            self.size -= self.items.pop(key)[1]
        self.items[key] = (value, size)
        self.size += size
        self.resize(self.capacity)

    def resize(self, capacity: int) -> None:
        self.capacity = capacity
        while self.size > self.capacity and len(self.items) > 1:
            _, (_, s) = self.items.popitem(last=False)
            self.size -= s


class ClipDataset:
    """Clips of `clip_length` consecutive keyframes over a set of sequences (see the module docstring)."""

    def __init__(self, sources: str | os.PathLike[str] | Iterable[str | os.PathLike[str]], classes: Sequence[str],
                 image_hw: tuple[int, int], clip_length: int = 8, future_steps: int = 12, max_range: float = 60.0,
                 label_source: LabelSource | None = None, min_visibility: float = DEFAULT_MIN_VISIBILITY,
                 cache_bytes: int = 256 * 1024 ** 2, index_cache: int = 64) -> None:
        if clip_length < 1:
            raise ValueError("clip_length must be at least 1")
        self.sequences = find_sequences(sources)
        self.classes = list(classes)
        self.image_hw = image_hw
        self.clip_length = clip_length
        self.future_steps = future_steps
        self.max_range = max_range
        self.label_source = label_source
        self.min_visibility = min_visibility
        self._images = _LRU(cache_bytes)
        self._indexes = _LRU(index_cache)
        self.lengths: list[int] = []
        self.cameras: tuple[str, ...] | None = None
        self.sim_versions: set[str | None] = set()
        self.annotated: set[str] = set()  # classes some sequence is labelled for (label sets aside)
        for k, path in enumerate(self.sequences):
            index = self.index(k)
            self.lengths.append(len(index))
            self.sim_versions.add(index.meta.sim_version)
            self.annotated.update(index.meta.annotated_classes)
            if self.cameras is None:
                self.cameras = tuple(index.meta.cameras)
            elif tuple(index.meta.cameras) != self.cameras:
                raise BadInput(f"{path} has cameras {index.meta.cameras}, others have {self.cameras}",
                               "train on sequences of one camera rig")
        self.clips = [(k, s) for k, n in enumerate(self.lengths) for s in clip_starts(n, clip_length)]

    @property
    def sim_version(self) -> str | None:
        """The one SIM_VERSION of the data (None: real data); mixed versions are an error."""
        if len(self.sim_versions) > 1:
            raise BadInput(f"the sequences come from different simulator versions: {sorted(map(str, self.sim_versions))}",
                           "regenerate them with one version")
        return next(iter(self.sim_versions), None)

    @property
    def cache_bytes(self) -> int:
        return self._images.capacity

    def set_cache_bytes(self, n: int) -> None:
        """Resize the image cache (a memory budget's choice), dropping the oldest images beyond it."""
        self._images.resize(n)

    def index(self, k: int) -> SequenceIndex:
        cached = self._indexes.get(k)
        if cached is None:
            cached = build_index(self.sequences[k], self.classes, self.label_source, self.min_visibility)
            self._indexes.put(k, cached, 1)
        return cached  # type: ignore[return-value]

    def targets(self, k: int, i: int) -> Targets:
        return frame_targets(self.index(k), i, self.classes, self.future_steps, self.max_range)

    def load_clip(self, k: int, start: int) -> Clip:
        n = self.clip_length
        frames = [self._images.get((k, i)) for i in range(start, start + n)]
        if any(f is None for f in frames):
            self._read_images(k, start)
            frames = [self._images.get((k, i)) for i in range(start, start + n)]
        if any(f is None for f in frames):
            raise BadInput(f"{self.sequences[k]}: keyframes {start}..{start + n - 1} could not be read")
        index = self.index(k)
        return Clip(
            sequence=k, start=start,
            images=np.stack([f[0] for f in frames]),  # type: ignore[index]
            lidar2img=np.stack([f[1] for f in frames]),  # type: ignore[index]
            timestamps_s=index.timestamps_s[start:start + n].copy(),
            poses=index.poses[start:start + n].copy(),
            targets=[self.targets(k, i) for i in range(start, start + n)],
            map_points=[None if index.maps[i] is None else points_in_ego(index.maps[i], index.poses[i], self.max_range)
                        for i in range(start, start + n)],
        )

    def _read_images(self, k: int, start: int) -> None:
        """Read sequence k front to back, decoding keyframes from `start` on while they fit in the cache."""
        path = self.sequences[k]
        budget = self._images.capacity
        used = 0
        for pos, kf in enumerate(SequenceReader(path).keyframes(with_gt=False)):
            if pos < start:
                continue
            images, lidar2img = keyframe_arrays(kf, self.cameras or (), self.image_hw, str(path))
            size = images.nbytes + lidar2img.nbytes
            if used + size > budget and pos >= start + self.clip_length:
                break
            self._images.put((k, pos), (images, lidar2img), size)
            used += size

    def statistics(self) -> dict[str, dict[str, np.ndarray]]:
        """Per class: box centres (M, 3), sizes (M, 3) and complete futures in the agent frame (A, T, 2).

        For anchor initialisation (k-means). One pass over the light indexes, no images.
        """
        out = {c: {"centres": [], "sizes": [], "futures": []} for c in self.classes}
        for k in range(len(self.sequences)):
            for i in range(self.lengths[k]):
                t = self.targets(k, i)
                for m in range(len(t.labels)):
                    c = out[self.classes[int(t.labels[m])]]
                    box = t.boxes[m].numpy()
                    c["centres"].append(box[:3])
                    c["sizes"].append(np.exp([box[4], box[3], box[5]]))  # (l, w, h)
                    if bool(t.future_valid[m].all()):
                        yaw = math.atan2(box[6], box[7])
                        rot = np.array([[math.cos(-yaw), -math.sin(-yaw)], [math.sin(-yaw), math.cos(-yaw)]])
                        c["futures"].append(t.future[m].numpy() @ rot.T)
        return {c: {k: np.asarray(v, np.float64) for k, v in d.items()} for c, d in out.items()}


def clip_starts(n: int, length: int) -> list[int]:
    """Non-overlapping clips covering n keyframes; the last one is shifted back to end at the sequence end."""
    if n < length:
        return []
    starts = list(range(0, n - length + 1, length))
    if starts[-1] + length < n:
        starts.append(n - length)
    return starts


def collate(clips: list[Clip], f: int, device: torch.device | None = None) -> tuple[FrameInput, list[Targets]]:
    """Frame f of every clip -> one batched model input and its targets (on `device`, if given)."""
    frame = FrameInput(
        images=torch.from_numpy(np.stack([c.images[f] for c in clips])),
        lidar2img=torch.from_numpy(np.stack([c.lidar2img[f] for c in clips])),
        timestamp=torch.tensor([c.timestamps_s[f] for c in clips], dtype=torch.float64),
        ego_pose=torch.from_numpy(np.stack([c.poses[f] for c in clips])).double(),
    )
    per_clip = [c.map_points[f] if c.map_points else None for c in clips]
    if any(p is not None for p in per_clip):
        pts, valid = pad_points(per_clip)
        frame.map_points, frame.map_valid = torch.from_numpy(pts), torch.from_numpy(valid)
    targets = [c.targets[f] for c in clips]
    if device is None:
        return frame, targets
    return frame.to(device), [t.to(device) for t in targets]
