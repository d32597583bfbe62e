"""Training data for the simulated-world segmenter: camera images whose instance masks are ground truth.

A sample is one camera image of one keyframe, kept compressed as it is in the sequence (JPEG image,
16-bit PNG instance-id mask) plus the class of each id, so a few thousand images cost tens of MB.
Batches are decoded, augmented (horizontal flip, brightness/contrast/colour jitter) and
letterboxed exactly like the vehicle letterboxes camera images, with the masks placed the same way.
A target instance is an id's visible pixels: its box is the box of those pixels, as a 2D segmenter
sees it (occluded parts are not the object's in the image).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import BadInput
from ..sequence.reader import SequenceReader
from .letterbox import PAD_VALUE, Letterbox

MIN_TARGET_PIXELS = 4  # instances smaller than this at input resolution are not trained on


@dataclass(frozen=True)
class Sample:
    jpeg: bytes
    mask_png: bytes
    classes: dict[int, int]  # instance id -> class index
    where: str  # sequence:keyframe:camera, for messages
    present: tuple[int, ...] = ()  # class index of each instance visible in this image (>= MIN_TARGET_PIXELS)


@dataclass
class Target:
    boxes: np.ndarray  # (G, 4) x1, y1, x2, y2 in input pixels
    classes: np.ndarray  # (G,) int64
    masks: np.ndarray  # (G, H/4, W/4) float32 in [0, 1]: pixel coverage at prototype resolution


def load_samples(paths: list[Path], names: tuple[str, ...], every: int = 1) -> list[Sample]:
    """One sample per camera image of every `every`-th keyframe of the sequences."""
    index = {n: i for i, n in enumerate(names)}
    out = []
    for path in paths:
        for kf in SequenceReader(path).keyframes():
            if kf.index % every:
                continue
            if not kf.gt_masks or kf.gt_boxes is None:
                raise BadInput(f"{path}: keyframe {kf.index} has no ground-truth instance masks",
                               "train on simulated sequences (edge-omen sim generate)")
            unknown = sorted({b.label for b in kf.gt_boxes} - set(index))
            if unknown:
                raise BadInput(f"{path}: classes {', '.join(unknown)} are not among {', '.join(names)}")
            classes = {b.track_id: index[b.label] for b in kf.gt_boxes}
            for cam, jpeg in kf.images.items():
                ids, counts = np.unique(kf.mask(cam), return_counts=True)
                present = tuple(classes[int(i)] for i, n in zip(ids, counts)
                                if i and int(i) in classes and n >= MIN_TARGET_PIXELS)
                out.append(Sample(jpeg, kf.gt_masks[cam], classes, f"{path.name}:{kf.index}:{cam}", present))
    return out


def sampling_weights(samples: list[Sample], nc: int) -> np.ndarray:
    """Per image, how often to draw it: the mean over its instances of sqrt(f_max / f_class), with f the
    instance frequency of each class over the data (1 for an image without instances). Rare classes
    (trailers, buses: a few % of objects) are then seen several times as often, common ones as before."""
    freq = np.bincount([c for s in samples for c in s.present], minlength=nc).astype(np.float64)
    boost = np.sqrt(freq.max() / np.maximum(freq, 1.0))
    w = np.array([boost[list(s.present)].mean() if s.present else 1.0 for s in samples])
    return w / w.sum()


def decode(sample: Sample) -> tuple[np.ndarray, np.ndarray]:
    img = cv2.imdecode(np.frombuffer(sample.jpeg, np.uint8), cv2.IMREAD_COLOR)
    mask = cv2.imdecode(np.frombuffer(sample.mask_png, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or mask is None or mask.shape != img.shape[:2]:
        raise BadInput(f"{sample.where}: image or mask cannot be decoded, or their sizes differ")
    return img, mask


def letterbox_mask(mask: np.ndarray, lb: Letterbox) -> np.ndarray:
    """An id mask placed like its image (nearest neighbour, 0 in the padding)."""
    nh, nw = lb.new_hw
    if (nh, nw) != mask.shape:
        mask = cv2.resize(mask, (nw, nh), interpolation=cv2.INTER_NEAREST)
    out = np.zeros(lb.dst_hw, mask.dtype)
    out[lb.top:lb.top + nh, lb.left:lb.left + nw] = mask
    return out


def make_batch(samples: list[Sample], imgsz: tuple[int, int], rng: np.random.Generator | None
               ) -> tuple[np.ndarray, list[Target]]:
    """(B, 3, H, W) float32 RGB in [0, 1] and one Target per image; rng None: no augmentation."""
    h, w = imgsz
    batch = np.empty((len(samples), 3, h, w), np.float32)
    targets = []
    for i, s in enumerate(samples):
        img, ids = decode(s)
        if rng is not None:
            if rng.random() < 0.5:
                img, ids = img[:, ::-1], ids[:, ::-1]
            img = _jitter(img, rng)
        lb = Letterbox.fit(img.shape[:2], imgsz)
        nh, nw = lb.new_hw
        boxed = np.full((h, w, 3), PAD_VALUE, np.uint8)
        boxed[lb.top:lb.top + nh, lb.left:lb.left + nw] = cv2.resize(np.ascontiguousarray(img), (nw, nh),
                                                                      interpolation=cv2.INTER_LINEAR)
        batch[i] = boxed[:, :, ::-1].transpose(2, 0, 1)
        targets.append(_targets(letterbox_mask(np.ascontiguousarray(ids), lb), s.classes))
    batch /= 255.0
    return batch, targets


def _targets(ids: np.ndarray, classes: dict[int, int]) -> Target:
    h, w = ids.shape
    boxes, labels, masks = [], [], []
    for i in np.unique(ids):
        if i == 0 or int(i) not in classes:
            continue
        binary = ids == i
        if binary.sum() < MIN_TARGET_PIXELS:
            continue
        rows, cols = np.flatnonzero(binary.any(1)), np.flatnonzero(binary.any(0))
        boxes.append([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1])
        labels.append(classes[int(i)])
        masks.append(cv2.resize(binary.astype(np.float32), (w // 4, h // 4), interpolation=cv2.INTER_AREA))
    if not boxes:
        return Target(np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros((0, h // 4, w // 4), np.float32))
    return Target(np.asarray(boxes, np.float32), np.asarray(labels, np.int64), np.stack(masks))


def _jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast and per-channel gain, mild: the world already varies light and weather."""
    gain = rng.uniform(0.75, 1.25) * rng.uniform(0.92, 1.08, 3)
    offset = rng.uniform(-20, 20)
    mean = img.mean()
    out = (img.astype(np.float32) - mean) * rng.uniform(0.8, 1.2) + mean
    return np.clip(out * gain + offset, 0, 255).astype(np.uint8)

