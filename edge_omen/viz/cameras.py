"""Camera overlays: 3D boxes projected as wireframes, and a contact sheet of all cameras of a keyframe."""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from ..prediction import Prediction
from ..sequence.records import Box3D, CameraCalibration, Keyframe
from .colours import UNLABELLED, class_colour

NEAR_M = 0.1
SHIFT = 3
FONT = cv2.FONT_HERSHEY_SIMPLEX
# Edges of geometry.box_corners' order (bottom face 0-3 counter-clockwise from front-left, top 4-7).
EDGES = ((1, 2), (5, 6), (0, 1), (3, 2), (4, 5), (7, 6), (1, 5), (2, 6))
FRONT_EDGES = ((0, 3), (4, 7), (0, 4), (3, 7))  # the front face, drawn lighter: it shows the heading
BOX_ALPHA = 0.8  # boxes are blended over the image so the object stays visible under its box
SURROUND_ROWS = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
LABEL_BAR = (24, 24, 24)


def _segment(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Clip a camera-frame segment to z >= NEAR_M."""
    if a[2] < NEAR_M and b[2] < NEAR_M:
        return None
    if a[2] < NEAR_M:
        a = a + (NEAR_M - a[2]) / (b[2] - a[2]) * (b - a)
    elif b[2] < NEAR_M:
        b = b + (NEAR_M - b[2]) / (a[2] - b[2]) * (a - b)
    return a, b


def draw_box(img: np.ndarray, cam: CameraCalibration, center: Sequence[float], size: Sequence[float], yaw: float,
             colour: tuple[int, int, int], scale: float = 1.0, thickness: int = 1, label: str | None = None) -> bool:
    """Draw one 3D box (ego frame) as a wireframe on `img` (the camera image scaled by `scale`).

    Returns whether any of it was in front of the camera."""
    from .. import geometry

    corners = geometry.box_corners(np.asarray(center, np.float64), np.asarray(size, np.float64), float(yaw))
    pts = geometry.transform(cam.ego_to_camera(), corners)
    k = cam.k_matrix
    drawn = False
    light = tuple(min(int(c + (255 - c) * 0.6), 255) for c in colour)
    for edges, col in ((EDGES, colour), (FRONT_EDGES, light)):
        for i, j in edges:
            seg = _segment(pts[i], pts[j])
            if seg is None:
                continue
            uv = [(k[0, 0] * p[0] / p[2] + k[0, 2], k[1, 1] * p[1] / p[2] + k[1, 2]) for p in seg]
            fixed = [(int(round(u * scale * (1 << SHIFT))), int(round(v * scale * (1 << SHIFT)))) for u, v in uv]
            cv2.line(img, fixed[0], fixed[1], col, thickness, cv2.LINE_AA, SHIFT)
            drawn = True
    if drawn and label:
        top = pts[4:][np.argmin(pts[4:, 1])]
        if top[2] > NEAR_M:
            u = k[0, 0] * top[0] / top[2] + k[0, 2]
            v = k[1, 1] * top[1] / top[2] + k[1, 2]
            cv2.putText(img, label, (int(u * scale), int(v * scale) - 3), FONT, 0.3 * max(scale / 2, 1), colour, 1,
                        cv2.LINE_AA)
    return drawn


def overlay(img: np.ndarray, cam: CameraCalibration, boxes: Sequence[Box3D] = (),
            predictions: Sequence[Prediction] = (), *, scale: float = 2.0, unlabelled: Sequence[str] = (),
            show_ids: bool = True) -> np.ndarray:
    """The camera image enlarged by `scale` with GT boxes (thin) and predictions (thick) drawn on it."""
    base = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    out = base.copy()
    for b in boxes:
        if b.visibility <= 0.0:
            continue
        col = UNLABELLED if b.label in unlabelled else class_colour(b.label)
        draw_box(out, cam, b.center, b.size, b.yaw, col, scale, 1, str(b.track_id) if show_ids else None)
    for p in predictions:
        draw_box(out, cam, p.center, p.size, p.yaw, class_colour(p.label), scale, 2,
                 f"{p.track_id} {p.score:.2f}" if show_ids else None)
    return cv2.addWeighted(out, BOX_ALPHA, base, 1.0 - BOX_ALPHA, 0.0)


def _rows(names: Sequence[str]) -> list[list[str]]:
    if set(names) == {n for row in SURROUND_ROWS for n in row}:
        return [list(r) for r in SURROUND_ROWS]
    return [list(names[i:i + 3]) for i in range(0, len(names), 3)]


def contact_sheet(keyframe: Keyframe, boxes: Sequence[Box3D] | None = None, predictions: Sequence[Prediction] = (),
                  *, scale: float = 2.0, unlabelled: Sequence[str] = (), show_ids: bool = True) -> np.ndarray:
    """Every camera of a keyframe (nuScenes layout for the surround rig) with boxes drawn, names on top."""
    boxes = (keyframe.boxes or ()) if boxes is None else boxes
    rows = _rows(list(keyframe.cameras))
    tiles: list[list[np.ndarray]] = []
    for row in rows:
        line = []
        for name in row:
            cam = keyframe.cameras[name]
            tile = overlay(keyframe.image(name), cam, boxes, predictions, scale=scale, unlabelled=unlabelled,
                           show_ids=show_ids)
            bar = np.full((16, tile.shape[1], 3), LABEL_BAR, np.uint8)
            cv2.putText(bar, name, (4, 12), FONT, 0.4, (230, 230, 230), 1, cv2.LINE_AA)
            line.append(np.vstack([bar, tile]))
        tiles.append(line)
    width = max(sum(t.shape[1] for t in line) for line in tiles)
    out_rows = []
    for line in tiles:
        strip = np.hstack(line)
        if strip.shape[1] < width:
            strip = np.hstack([strip, np.zeros((strip.shape[0], width - strip.shape[1], 3), np.uint8)])
        out_rows.append(strip)
    return np.vstack(out_rows)
