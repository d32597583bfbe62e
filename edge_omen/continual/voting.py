"""Segmenter-guided filtering by 3D->2D keypoint voting (method.md §2), for one keyframe at a time.

A proposal of class c is confirmed when, in at least one camera, one mask of class c holds more than
half of its N_K keypoints (points behind the camera or outside the image count as outside). Proposals
are visited in descending confidence; a mask that confirms one is removed, and so is the same object's
mask in every other view, so a less confident duplicate of that object (even one whose box does not
overlap it, IoU 0) finds nothing left to claim. Unconfirmed proposals stay as labels with weight 0.

Proposals of tracks that already passed theta in an earlier keyframe skip the test (they are kept), but
still consume the mask they fall in (**ours**), so a new duplicate cannot claim an already-known object.
"The same object in another view" (**ours**): in each other view, the mask of class c holding more than
half of the keypoints that land inside that view's image.

Pixels: pixel (i, j)'s centre is at image coordinates (i, j) (OpenCV's convention, which the cameras'
calibration and the simulator share), so a projected point (u, v) falls in pixel (round(u), round(v)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator, Literal, Mapping, Sequence

import numpy as np

from ..segment.instance import Instance
from ..sequence.records import CameraCalibration
from .proposals import Proposal

Decision = Literal["accepted", "zero", "skipped"]
MIN_DEPTH_M = 1e-5  # as the model's projection: a point not in front of the camera is not in the image


@dataclass(frozen=True)
class Vote:
    decision: Decision
    masks: tuple[tuple[str, int], ...]  # (camera, index into that camera's masks) this proposal consumed
    best: int  # most keypoints inside one same-class mask of one view (before any was consumed by it)


def project_keypoints(keypoints: np.ndarray, camera: CameraCalibration) -> np.ndarray:
    """(N_K, 3) ego points -> (N_K, 2) integer pixels (column, row); (-1, -1) behind or outside the image."""
    uv, depth = camera.project(np.asarray(keypoints, np.float64).reshape(-1, 3))
    px = np.floor(uv + 0.5)  # pixel centres at integer coordinates
    ok = (depth > MIN_DEPTH_M) & np.isfinite(px).all(1)
    ok &= (px[:, 0] >= 0) & (px[:, 0] < camera.width) & (px[:, 1] >= 0) & (px[:, 1] < camera.height)
    out = np.full((len(px), 2), -1, np.int64)
    out[ok] = px[ok].astype(np.int64)
    return out


def count_inside(pixels: np.ndarray, mask: Instance) -> int:
    """How many of the (N, 2) pixels (from project_keypoints) lie on the mask."""
    seen = pixels[:, 0] >= 0
    cols = pixels[seen, 0] - mask.origin[0]
    rows = pixels[seen, 1] - mask.origin[1]
    h, w = mask.roi.shape
    ok = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    return int(mask.roi[rows[ok], cols[ok]].sum())


def filter_frame(proposals: Sequence[Proposal], masks: Mapping[str, Sequence[Instance]],
                 cameras: Mapping[str, CameraCalibration], confirmed: set[int]) -> list[Vote]:
    """One vote per proposal, in the order given. `confirmed`: track ids that passed theta earlier."""
    alive = {cam: [True] * len(masks.get(cam, ())) for cam in cameras}
    votes: list[Vote | None] = [None] * len(proposals)
    order = sorted(range(len(proposals)), key=lambda i: -proposals[i].score)  # stable: ties keep their order
    for i in order:
        p = proposals[i]
        pixels = {cam: project_keypoints(p.keypoints, calib) for cam, calib in cameras.items()}
        counts = {cam: [count_inside(pixels[cam], m) if alive[cam][k] and m.label == p.label else -1
                        for k, m in enumerate(masks.get(cam, ()))] for cam in cameras}
        best_cam, best_k, best = None, -1, 0
        for cam in cameras:  # the view and mask with the most keypoints; first camera wins ties
            for k, n in enumerate(counts[cam]):
                if n > best:
                    best_cam, best_k, best = cam, k, n
        holds = best * 2 > len(p.keypoints)  # strictly more than half of all N_K keypoints
        consumed: list[tuple[str, int]] = []
        if holds:
            assert best_cam is not None
            consumed.append((best_cam, best_k))
            for cam in cameras:  # the same object in the other views
                seen = int((pixels[cam][:, 0] >= 0).sum())
                if cam == best_cam or not seen:
                    continue
                k = int(np.argmax(counts[cam])) if counts[cam] else -1
                if k >= 0 and counts[cam][k] * 2 > seen:
                    consumed.append((cam, k))
            for cam, k in consumed:
                alive[cam][k] = False
        decision: Decision = "skipped" if p.track_id in confirmed else ("accepted" if holds else "zero")
        votes[i] = Vote(decision, tuple(consumed), best)
    return [v for v in votes if v is not None]


def filter_sequence(frames: Iterable[tuple[Sequence[Proposal], Mapping[str, Sequence[Instance]],
                                           Mapping[str, CameraCalibration]]]) -> Iterator[list[Vote]]:
    """(proposals, masks, cameras) of every keyframe in time order -> votes, streamed. A track is
    confirmed once it has been a proposal in an earlier keyframe."""
    confirmed: set[int] = set()
    for props, frame_masks, cams in frames:
        yield filter_frame(props, frame_masks, cams, confirmed)
        confirmed |= {p.track_id for p in props}


def weight(vote: Vote) -> float:
    """The label's loss weight: 0 for an unconfirmed proposal (matched in training, no loss)."""
    return 0.0 if vote.decision == "zero" else 1.0
