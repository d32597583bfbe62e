"""A preview of one keyframe of a sequence file: the cameras with boxes beside a bird's-eye view.

Reads only the file (calibration, poses, boxes and images as written), so it shows what a consumer
of the sequence gets. Ground truth (`/gt/instances`) is used when the file has it, else annotations;
classes present but not annotated are drawn grey. Trajectories are the tracks' centres over the
neighbouring keyframes, moved into this keyframe's ego frame.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import UsageError
from ..sequence.map_points import keyframe_points
from ..sequence.reader import SequenceReader
from ..sequence.records import Box3D
from .bev import draw_bev
from .cameras import contact_sheet
from .picture import write_picture

FUTURE_KEYFRAMES = 12  # 6 s at 2 Hz
PAST_KEYFRAMES = 4
TITLE_BAR = 26


def _tracks(frames: list[tuple[np.ndarray, tuple[Box3D, ...]]], i: int, span: range) -> dict[int, np.ndarray]:
    """Centres of keyframe i's tracks at keyframes in `span`, in keyframe i's ego frame."""
    pose_i, boxes_i = frames[i]
    inv = np.linalg.inv(pose_i)
    wanted = {b.track_id for b in boxes_i}
    out: dict[int, list[np.ndarray]] = {t: [] for t in wanted}
    for j in span:
        if not 0 <= j < len(frames):
            continue
        pose_j, boxes_j = frames[j]
        for b in boxes_j:
            if b.track_id in wanted:
                p = pose_j @ np.array([b.center[0], b.center[1], b.center[2], 1.0])
                out[b.track_id].append((inv @ p)[:2])
    return {t: np.array(v).reshape(-1, 2) for t, v in out.items() if v}


def render_preview(path: str | os.PathLike[str], keyframe: int = 0, *, scale: float = 2.0, range_m: float = 40.0
                   ) -> np.ndarray:
    reader = SequenceReader(path)
    frames: list[tuple[np.ndarray, tuple[Box3D, ...]]] = []
    chosen = None
    for kf in reader.keyframes(with_images=True, with_gt=True):
        boxes = kf.gt_boxes if kf.gt_boxes is not None else (kf.boxes or ())
        frames.append((kf.ego_pose.matrix(), boxes))
        if kf.index == keyframe:
            chosen = kf
        elif chosen is None:
            kf.images.clear()
    if chosen is None:
        raise UsageError(f"{path} has {len(frames)} keyframes; --keyframe {keyframe} is not one of them",
                         f"choose 0..{len(frames) - 1}" if frames else "the file holds no keyframe")
    meta = reader.meta
    boxes = frames[keyframe][1]
    annotated = set(meta.annotated_classes)
    unlabelled = sorted({b.label for b in boxes} - annotated) if chosen.gt_boxes is not None else []
    sheet = contact_sheet(chosen, boxes, scale=scale, unlabelled=unlabelled)
    future = _tracks(frames, keyframe, range(keyframe, keyframe + FUTURE_KEYFRAMES + 1))
    past = _tracks(frames, keyframe, range(keyframe - PAST_KEYFRAMES, keyframe + 1))
    near = [b for b in boxes if abs(b.center[0]) < range_m * 1.5 and abs(b.center[1]) < range_m * 1.5]
    bev = draw_bev(near, trajectories=future, past=past, range_m=range_m, size_px=sheet.shape[0],
                   unlabelled=unlabelled, title="bird's-eye view, 6 s futures",
                   map_points=keyframe_points(chosen, range_m * 1.5))
    body = np.hstack([sheet, bev])
    bar = np.full((TITLE_BAR, body.shape[1], 3), 18, np.uint8)
    extra = meta.extra
    look = ", ".join(extra[k] for k in ("layout", "time_of_day", "weather", "ego_plan") if k in extra)
    text = (f"{meta.sequence_id}  keyframe {keyframe} of {len(frames)}  sim {meta.sim_version or '-'}  {look}  "
            f"{len(boxes)} objects")
    cv2.putText(bar, text, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (235, 235, 235), 1, cv2.LINE_AA)
    return np.vstack([bar, body])


def write_preview(path: str | os.PathLike[str], out: str | os.PathLike[str], keyframe: int = 0, **kw: float) -> Path:
    if Path(out).suffix.lower() != ".png":
        raise UsageError(f"--out must name a .png file, got {out}")
    return write_picture(out, render_preview(path, keyframe, **kw))
