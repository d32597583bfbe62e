"""A copy of a sequence that keeps only some classes' labels: one incremental step's view of a scene.

In a class-incremental step only that step's classes are labelled ("remove the annotations for all
other classes", the paper's splits), and a sequence file never changes once written, so a step gets
its own copy. The copy holds every keyframe's images (bytes unchanged), calibration, ego pose,
filtered annotations and, for simulated data, the ground truth; CAN frames and the ego poses between
keyframes are not copied (an imported dataset has none).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import BadInput
from ..sequence.reader import SequenceReader
from ..sequence.writer import SequenceWriter


def relabelled_copy(src: str | os.PathLike[str], dst: str | os.PathLike[str], classes: tuple[str, ...]) -> dict[str, int]:
    """Write `dst` as `src` with annotations of `classes` only (annotated_classes = `classes`) -> boxes per class."""
    reader = SequenceReader(src)
    meta = reader.meta
    missing = [c for c in classes if c not in meta.annotated_classes]
    if missing:
        raise BadInput(f"{src} has no labels for {', '.join(missing)} (it labels {', '.join(meta.annotated_classes)})",
                       "a step can only keep classes its sequences label")
    new_meta = dataclasses.replace(meta, annotated_classes=tuple(classes), format_version="",
                                   extra={**meta.extra, "relabelled_from": Path(src).name})
    counts = {c: 0 for c in classes}
    writer: SequenceWriter | None = None
    try:
        for kf in reader.keyframes(with_images=True, with_gt=True):
            if writer is None:
                writer = SequenceWriter(dst, new_meta, [kf.cameras[c] for c in meta.cameras], flush_interval_s=5.0)
            for cam in meta.cameras:
                writer.write_calibration(kf.cameras[cam], kf.timestamp_ns)
            writer.write_pose(kf.timestamp_ns, kf.ego_pose)
            for cam in meta.cameras:
                writer.write_image(cam, kf.image_times_ns[cam], kf.images[cam])
            boxes = None if kf.boxes is None else [b for b in kf.boxes if b.label in classes]
            for b in boxes or ():
                counts[b.label] += 1
            masks = {c: cv2.imdecode(np.frombuffer(m, np.uint8), cv2.IMREAD_UNCHANGED) for c, m in (kf.gt_masks or {}).items()}
            writer.write_keyframe(kf.timestamp_ns, kf.image_times_ns, boxes=boxes, gt_boxes=kf.gt_boxes,
                                  gt_masks=masks or None)
        if writer is None:
            raise BadInput(f"{src} has no keyframes")
        writer.close()
    except BaseException:
        if writer is not None:
            writer.discard()  # made from `src`, which is still there: half of it is worth nothing
        raise
    return counts
