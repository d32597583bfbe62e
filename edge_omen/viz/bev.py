"""Bird's-eye view of one keyframe: ground-truth boxes, predicted boxes with their top modes, trajectories.

Everything is in the keyframe's ego frame (base_link): the ego sits in the middle facing up (x forward
is up, y left is left). The map, where the sequence has one, underneath as dashes along its lanes and
walkways; ground truth filled and translucent; predictions as outlines with their id and score, and
their first `modes` modes (sorted by score, the best brightest) as lines.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import cv2
import numpy as np

from ..prediction import Prediction
from ..sequence.records import Box3D
from ..sim.ego import CENTRE_AHEAD_M, EGO_SIZE
from .colours import EGO, UNLABELLED, class_colour

BACKGROUND = (30, 30, 34)
RING = (70, 70, 76)
LANE, WALKWAY = (96, 96, 104), (120, 104, 72)
TEXT = (220, 220, 220)
FONT = cv2.FONT_HERSHEY_SIMPLEX
SHIFT = 3
EGO_SIZE_M = EGO_SIZE[:2]  # the simulated vehicle; a real one's size only changes this outline
MODE_ALPHA = (1.0, 0.6, 0.4, 0.3, 0.25, 0.2)


class _Canvas:
    def __init__(self, size_px: int, range_m: float) -> None:
        self.img = np.full((size_px, size_px, 3), BACKGROUND, np.uint8)
        self.c = size_px / 2.0
        self.ppm = (size_px / 2.0) / range_m

    def px(self, xy: np.ndarray) -> np.ndarray:
        """Ego-frame points (N, 2) -> fixed-point pixel coordinates (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        u = self.c - xy[:, 1] * self.ppm
        v = self.c - xy[:, 0] * self.ppm
        return np.round(np.stack([u, v], axis=1) * (1 << SHIFT)).astype(np.int32)

    def ipx(self, xy: tuple[float, float]) -> tuple[int, int]:
        return int(self.c - xy[1] * self.ppm), int(self.c - xy[0] * self.ppm)


def _footprint(center: tuple[float, ...], size: tuple[float, ...], yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    l, w = size[0] / 2, size[1] / 2
    local = np.array([[l, w], [-l, w], [-l, -w], [l, -w]])
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center[:2])


def _rings(cv: _Canvas, range_m: float) -> None:
    step = 10.0 if range_m <= 60 else 20.0
    r = step
    while r <= range_m * 1.42:
        cv2.circle(cv.img, (int(cv.c), int(cv.c)), int(r * cv.ppm), RING, 1, cv2.LINE_AA)
        if r <= range_m:
            cv2.putText(cv.img, f"{r:g} m", (int(cv.c + 3), int(cv.c - r * cv.ppm) + 12), FONT, 0.35, RING, 1,
                        cv2.LINE_AA)
        r += step
    cv2.line(cv.img, (int(cv.c), 0), (int(cv.c), cv.img.shape[0]), RING, 1)
    cv2.line(cv.img, (0, int(cv.c)), (cv.img.shape[1], int(cv.c)), RING, 1)


def _ego(cv: _Canvas) -> None:
    poly = cv.px(_footprint((CENTRE_AHEAD_M, 0.0), EGO_SIZE_M, 0.0))
    cv2.fillConvexPoly(cv.img, poly, (90, 90, 90), cv2.LINE_AA, SHIFT)
    cv2.polylines(cv.img, [poly], True, EGO, 1, cv2.LINE_AA, SHIFT)
    tip = cv.px(np.array([[CENTRE_AHEAD_M + EGO_SIZE_M[0] / 2 + 1.5, 0.0],
                          [CENTRE_AHEAD_M + EGO_SIZE_M[0] / 2, 0.0]]))
    cv2.arrowedLine(cv.img, tuple(tip[1]), tuple(tip[0]), EGO, 1, cv2.LINE_AA, SHIFT, 0.5)


def _heading_tick(cv: _Canvas, center: tuple[float, ...], size: tuple[float, ...], yaw: float,
                  colour: tuple[int, int, int], thickness: int) -> None:
    c, s = math.cos(yaw), math.sin(yaw)
    front = np.array([center[0] + c * size[0] / 2, center[1] + s * size[0] / 2])
    pts = cv.px(np.stack([np.asarray(center[:2]), front]))
    cv2.line(cv.img, tuple(pts[0]), tuple(pts[1]), colour, thickness, cv2.LINE_AA, SHIFT)


def _polyline(cv: _Canvas, xy: np.ndarray, colour: tuple[int, int, int], thickness: int, alpha: float = 1.0,
              dots: bool = False) -> None:
    if len(xy) < 1:
        return
    pts = cv.px(xy)
    layer = cv.img.copy() if alpha < 1.0 else cv.img
    if len(pts) > 1:
        cv2.polylines(layer, [pts], False, colour, thickness, cv2.LINE_AA, SHIFT)
    if dots:
        for p in pts:
            cv2.circle(layer, tuple(p), 2 << SHIFT, colour, -1, cv2.LINE_AA, SHIFT)
    if alpha < 1.0:
        cv2.addWeighted(layer, alpha, cv.img, 1.0 - alpha, 0.0, dst=cv.img)


def _map(cv: _Canvas, points: np.ndarray) -> None:
    """Map points (q, 5) of sequence.map_points.points_in_ego as dashes along their direction: 2 m apart, 1.2 m long."""
    for walk, colour in ((False, LANE), (True, WALKWAY)):
        p = points[(points[:, 4] > 0.5) == walk]
        if len(p):
            ends = np.stack([p[:, :2] - 0.6 * p[:, 2:4], p[:, :2] + 0.6 * p[:, 2:4]], axis=1)  # (q, 2, 2)
            cv2.polylines(cv.img, list(cv.px(ends.reshape(-1, 2)).reshape(-1, 2, 2)), False, colour, 1, cv2.LINE_AA,
                          SHIFT)


def draw_bev(
    gt_boxes: Sequence[Box3D] = (),
    predictions: Sequence[Prediction] = (),
    trajectories: Mapping[int, np.ndarray] | None = None,
    *,
    past: Mapping[int, np.ndarray] | None = None,
    range_m: float = 40.0,
    size_px: int = 640,
    modes: int = 3,
    unlabelled: Sequence[str] = (),
    show_ids: bool = True,
    title: str | None = None,
    map_points: np.ndarray | None = None,
) -> np.ndarray:
    """A (size_px, size_px, 3) BGR picture.

    `trajectories`: track id -> (T, 2) future centre positions (ground truth), ego frame; `past` the same
    for where the track came from. `unlabelled`: classes drawn grey (present but not annotated).
    `map_points`: the keyframe's map in its ego frame (sequence.map_points.points_in_ego), or None.
    """
    if not range_m > 0 or size_px < 64:
        raise ValueError(f"draw_bev needs range_m > 0 and size_px >= 64, got {range_m}, {size_px}")
    cv = _Canvas(size_px, range_m)
    _rings(cv, range_m)
    if map_points is not None:
        _map(cv, map_points)
    labels = {b.track_id: b.label for b in gt_boxes}
    colour_of = lambda label: UNLABELLED if label in unlabelled else class_colour(label)  # noqa: E731
    for tid, xy in (past or {}).items():
        _polyline(cv, np.asarray(xy), (110, 110, 110), 1)
    overlay = cv.img.copy()
    for b in gt_boxes:
        cv2.fillConvexPoly(overlay, cv.px(_footprint(b.center, b.size, b.yaw)), colour_of(b.label), cv2.LINE_AA, SHIFT)
    cv2.addWeighted(overlay, 0.45, cv.img, 0.55, 0.0, dst=cv.img)
    for b in gt_boxes:
        col = colour_of(b.label)
        cv2.polylines(cv.img, [cv.px(_footprint(b.center, b.size, b.yaw))], True, col, 1, cv2.LINE_AA, SHIFT)
        _heading_tick(cv, b.center, b.size, b.yaw, col, 1)
    for tid, xy in (trajectories or {}).items():
        xy = np.asarray(xy)
        if len(xy):
            _polyline(cv, xy, colour_of(labels.get(tid, "")), 1, dots=True)
    for p in predictions:
        col = class_colour(p.label)
        k = min(modes, len(p.modes))
        for m in range(k - 1, -1, -1):
            path = np.concatenate([np.asarray(p.center[:2])[None], np.asarray(p.modes[m])], axis=0)
            _polyline(cv, path, col, 2 if m == 0 else 1, MODE_ALPHA[min(m, len(MODE_ALPHA) - 1)])
        poly = cv.px(_footprint(p.center, p.size, p.yaw))
        cv2.polylines(cv.img, [poly], True, col, 2, cv2.LINE_AA, SHIFT)
        _heading_tick(cv, p.center, p.size, p.yaw, col, 2)
        if show_ids:
            u, v = cv.ipx((p.center[0], p.center[1]))
            cv2.putText(cv.img, f"{p.track_id} {p.score:.2f}", (u + 6, v + 12), FONT, 0.33, col, 1, cv2.LINE_AA)
    if show_ids:
        for b in gt_boxes:
            if abs(b.center[0]) < range_m and abs(b.center[1]) < range_m:
                u, v = cv.ipx((b.center[0], b.center[1]))
                cv2.putText(cv.img, str(b.track_id), (u + 5, v - 4), FONT, 0.32, TEXT, 1, cv2.LINE_AA)
    _ego(cv)
    _legend(cv, sorted({b.label for b in gt_boxes} | {p.label for p in predictions}), unlabelled, bool(predictions))
    if title:
        cv2.putText(cv.img, title, (8, 18), FONT, 0.45, TEXT, 1, cv2.LINE_AA)
    return cv.img


def _legend(cv: _Canvas, labels: list[str], unlabelled: Sequence[str], with_predictions: bool) -> None:
    y = cv.img.shape[0] - 10 - 14 * (len(labels) + (2 if with_predictions else 0))
    for label in labels:
        col = UNLABELLED if label in unlabelled else class_colour(label)
        cv2.rectangle(cv.img, (8, y - 8), (18, y + 1), col, -1)
        name = f"{label} (not annotated)" if label in unlabelled else label
        cv2.putText(cv.img, name, (24, y), FONT, 0.36, TEXT, 1, cv2.LINE_AA)
        y += 14
    if with_predictions:
        cv2.rectangle(cv.img, (8, y - 8), (18, y + 1), TEXT, -1)
        cv2.putText(cv.img, "filled: ground truth", (24, y), FONT, 0.36, TEXT, 1, cv2.LINE_AA)
        cv2.rectangle(cv.img, (8, y + 6), (18, y + 15), TEXT, 1)
        cv2.putText(cv.img, "outline: prediction, lines: top modes", (24, y + 14), FONT, 0.36, TEXT, 1, cv2.LINE_AA)
