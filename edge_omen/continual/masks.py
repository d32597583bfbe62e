"""Where the filter's instance masks come from: the segmenter, or precomputed `.npz` files.

A mask source is a function keyframe -> {camera: [Instance, ...]} (segment.instance.Instance: class,
score, box, boolean mask at the camera's resolution). `segmenter_masks` prompts a segmenter with the old
class names only; `PrecomputedMasks` reads masks delivered with the data (a class pack's `masks` role,
one file per sequence, named by the sequence's SHA-256 or id); `ground_truth_masks` writes such a file
from the simulator's instance masks (a perfect segmenter, for experiments and tests).

Precomputed mask file (`.npz`, loaded with allow_pickle=False; docs/continual.md):
    format "edge_omen.masks", version 1, sequence_id, classes (K,) str, cameras (C,) str,
    timestamps_ns (F,) int64               keyframe timestamps
    ids (F, C, H, W) uint16                pixel -> instance number in that image, 0 = none
    instance_class (F, C, N) int16         class index of instance n at [..., n - 1]; -1 = unused
    instance_score (F, C, N) float32
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy import ndimage

from ..durable import atomic_write
from ..errors import BadInput, InputMissing
from ..segment.instance import Instance
from ..segment.segmenter import Segmenter
from ..sequence.reader import SequenceReader
from ..sequence.records import Keyframe

FORMAT = "edge_omen.masks"
VERSION = 1

MaskSource = Callable[[Keyframe], dict[str, list[Instance]]]


def segmenter_masks(segmenter: Segmenter, classes: Sequence[str]) -> MaskSource:
    """Ask the segmenter, prompted with `classes` (the old ones), about every camera of a keyframe."""
    def source(kf: Keyframe) -> dict[str, list[Instance]]:
        try:
            images = {cam: kf.image(cam) for cam in kf.images}
        except ValueError as e:
            raise BadInput(str(e)) from None
        return {cam: list(v) for cam, v in segmenter.segment(images, list(classes)).require_known().items()}

    return source


def instances_from_ids(ids: np.ndarray, labels: Sequence[str | None], scores: Sequence[float]) -> list[Instance]:
    """An instance-number image (H, W) -> one Instance per numbered instance with a label (best first)."""
    out = []
    for n, window in enumerate(ndimage.find_objects(ids), start=1):
        if window is None or n > len(labels) or labels[n - 1] is None:
            continue
        rows, cols = window
        roi = ids[window] == n
        box = (float(cols.start), float(rows.start), float(cols.stop), float(rows.stop))
        out.append(Instance(str(labels[n - 1]), float(scores[n - 1]), box, ids.shape, (cols.start, rows.start), roi))
    return sorted(out, key=lambda m: -m.score)


class PrecomputedMasks:
    """Masks of one sequence from a precomputed file, looked up by keyframe timestamp."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputMissing(self.path, "precomputed masks file")
        try:
            with np.load(self.path, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as e:
            raise BadInput(f"{self.path} is not a readable masks file: {e}") from None
        missing = {"format", "version", "sequence_id", "classes", "cameras", "timestamps_ns", "ids",
                   "instance_class", "instance_score"} - set(a)
        if missing or str(a["format"]) != FORMAT:
            raise BadInput(f"{self.path} is not an {FORMAT} file" + (f" (lacks {sorted(missing)})" if missing else ""))
        if int(a["version"]) != VERSION:
            raise BadInput(f"{self.path}: masks format version {int(a['version'])} (this build reads {VERSION})")
        self.sequence_id = str(a["sequence_id"])
        self.classes = tuple(str(c) for c in a["classes"])
        self.cameras = tuple(str(c) for c in a["cameras"])
        ids, cls, score = a["ids"], a["instance_class"], a["instance_score"]
        f, c = len(a["timestamps_ns"]), len(self.cameras)
        if ids.dtype != np.uint16 or ids.ndim != 4 or ids.shape[:2] != (f, c) or cls.shape[:2] != (f, c) \
                or score.shape != cls.shape or int(cls.max(initial=-1)) >= len(self.classes) or ids.max(initial=0) > cls.shape[2]:
            raise BadInput(f"{self.path}: arrays do not fit together (ids {ids.shape} {ids.dtype}, "
                           f"instance_class {cls.shape}, {f} keyframes, {c} cameras, {len(self.classes)} classes)")
        self._ids, self._cls, self._score = ids, cls, score
        self._frame = {int(t): k for k, t in enumerate(a["timestamps_ns"])}

    def __call__(self, kf: Keyframe) -> dict[str, list[Instance]]:
        k = self._frame.get(kf.timestamp_ns)
        if k is None:
            raise BadInput(f"{self.path} has no masks for keyframe {kf.index} (t = {kf.timestamp_ns} ns) "
                           f"of {self.sequence_id}")
        out = {}
        for j, cam in enumerate(self.cameras):
            labels = [self.classes[i] if i >= 0 else None for i in self._cls[k, j]]
            out[cam] = instances_from_ids(self._ids[k, j], labels, self._score[k, j])
        return out


def write_masks(path: Path, sequence_id: str, classes: Sequence[str], cameras: Sequence[str],
                frames: Sequence[tuple[int, Mapping[str, Sequence[Instance]]]], image_hw: tuple[int, int]) -> None:
    """Write a precomputed masks file. Where instances overlap, the higher-scoring one keeps the pixel."""
    n = max([len(v) for _, per_cam in frames for v in per_cam.values()] + [1])
    if n > np.iinfo(np.uint16).max:
        raise BadInput(f"{n} instances in one image: more than a masks file holds")
    cls_index = {c: i for i, c in enumerate(classes)}
    ids = np.zeros((len(frames), len(cameras), *image_hw), np.uint16)
    inst_cls = np.full((len(frames), len(cameras), n), -1, np.int16)
    inst_score = np.zeros((len(frames), len(cameras), n), np.float32)
    for k, (_, per_cam) in enumerate(frames):
        for j, cam in enumerate(cameras):
            ranked = sorted(per_cam.get(cam, ()), key=lambda m: -m.score)  # instance 1 = the best
            for number, m in enumerate(ranked, start=1):
                if m.image_hw != tuple(image_hw):
                    raise BadInput(f"{sequence_id} {cam}: mask of size {m.image_hw}, the file holds {image_hw}")
                if m.label not in cls_index:
                    raise BadInput(f"{sequence_id} {cam}: mask class {m.label!r} not among {list(classes)}")
                inst_cls[k, j, number - 1] = cls_index[m.label]
                inst_score[k, j, number - 1] = m.score
            for number in range(len(ranked), 0, -1):  # worst first, so the best paints last
                m = ranked[number - 1]
                x0, y0 = m.origin
                h, w = m.roi.shape
                ids[k, j, y0:y0 + h, x0:x0 + w][m.roi] = number
    buf = io.BytesIO()
    np.savez_compressed(buf, format=np.array(FORMAT), version=np.array(VERSION), sequence_id=np.array(sequence_id),
                        classes=np.array(list(classes), dtype=str), cameras=np.array(list(cameras), dtype=str),
                        timestamps_ns=np.array([t for t, _ in frames], np.int64), ids=ids,
                        instance_class=inst_cls, instance_score=inst_score)
    atomic_write(path, buf.getvalue())


def ground_truth_masks(sequence: str | os.PathLike[str], classes: Sequence[str], out: Path) -> Path:
    """A masks file from a simulated sequence's own instance masks (every object of `classes`)."""
    reader = SequenceReader(sequence)
    cams = tuple(reader.meta.cameras)
    frames = []
    image_hw = None
    for kf in reader.keyframes(with_images=False):
        if not kf.gt_masks or kf.gt_boxes is None:
            raise BadInput(f"{sequence}: keyframe {kf.index} has no ground-truth masks")
        label = {b.track_id: b.label for b in kf.gt_boxes if b.label in classes}
        per_cam = {}
        for cam in cams:
            track_ids = kf.mask(cam)
            image_hw = track_ids.shape
            per_cam[cam] = instances_from_ids(*_by_track(track_ids, label))
        frames.append((kf.timestamp_ns, per_cam))
    if image_hw is None:
        raise BadInput(f"{sequence} has no keyframes")
    write_masks(out, reader.meta.sequence_id, classes, cams, frames, image_hw)  # type: ignore[arg-type]
    return out


def _by_track(track_ids: np.ndarray, label: Mapping[int, str]) -> tuple[np.ndarray, list[str | None], list[float]]:
    """Track-id image -> (instance-number image, labels, scores) keeping only the labelled tracks."""
    present = [int(t) for t in np.unique(track_ids) if t and int(t) in label]
    numbers = np.zeros(track_ids.shape, np.uint16)
    for n, t in enumerate(present, start=1):
        numbers[track_ids == t] = n
    return numbers, [label[t] for t in present], [1.0] * len(present)


def find_masks(masks: Mapping[str, Path], sequence: Path, sequence_id: str, sha256: Callable[[Path], str]
               ) -> PrecomputedMasks:
    """The masks file of one sequence, keyed by its id or its SHA-256 (as class packs name them)."""
    path = masks.get(sequence_id) or masks.get(sha256(sequence))
    if path is None:
        raise BadInput(f"no precomputed masks for sequence {sequence_id} ({sequence})",
                       "deliver one .npz per sequence, named by its SHA-256 or id, or use a segmenter")
    pm = PrecomputedMasks(path)
    if pm.sequence_id != sequence_id:
        raise BadInput(f"{path} holds the masks of {pm.sequence_id}, not of {sequence_id}")
    return pm


def masks_directory(folder: Path) -> dict[str, Path]:
    """Every `<key>.npz` in a folder, by key (a sequence's SHA-256 or id)."""
    if not folder.is_dir():
        raise InputMissing(folder, "masks directory")
    return {p.stem: p for p in sorted(folder.glob("*.npz"))}
