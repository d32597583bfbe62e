"""The accuracy-matrix picture: mAP_f of every class after every incremental step (OpenCV, PNG).

Top: the matrix as a heatmap (rows = classes in learning order, columns = steps, value in percent;
grey = not learned yet). Bottom: the same numbers as one line per class over the steps, which is what
shows forgetting at a glance. With base classes, the FPP is written under the title.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..metrics.forgetting import AccuracyMatrix
from .picture import write_picture

FONT = cv2.FONT_HERSHEY_SIMPLEX
WHITE, BLACK, GREY, LIGHT = (255, 255, 255), (20, 20, 20), (150, 150, 150), (225, 225, 225)
CELL_W, CELL_H, LEFT, TOP = 96, 34, 150, 70
CHART_H = 220
# distinct line colours (BGR) for up to 10 classes, then repeated
LINE_COLOURS = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
                (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23))


def _text(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.45, colour=BLACK, thick: int = 1,
          centre: bool = False) -> None:
    if centre:
        (w, h), _ = cv2.getTextSize(s, FONT, scale, thick)
        org = (org[0] - w // 2, org[1] + h // 2)
    cv2.putText(img, s, org, FONT, scale, colour, thick, cv2.LINE_AA)


def _colour(v: float) -> tuple[int, int, int]:
    lut = cv2.applyColorMap(np.array([[int(round(255 * min(max(v, 0.0), 1.0)))]], np.uint8), cv2.COLORMAP_VIRIDIS)
    return tuple(int(c) for c in lut[0, 0])


def render_accuracy_matrix(m: AccuracyMatrix, base_classes: Sequence[str] | None = None,
                           title: str = "mAP_f (%) after each step") -> np.ndarray:
    """The picture as a BGR image (H, W, 3)."""
    n_c, n_s = m.values.shape
    width = LEFT + n_s * CELL_W + 90
    grid_bottom = TOP + n_c * CELL_H
    height = grid_bottom + 40 + CHART_H + 40 + 20 * ((n_c + 2) // 3)
    img = np.full((height, width, 3), 255, np.uint8)
    _text(img, title, (12, 26), 0.6, thick=1)
    if base_classes:
        _text(img, f"FPP on {', '.join(base_classes)}: {m.fpp(base_classes):.2f} pp", (12, 50), 0.45, GREY)
    for j, step in enumerate(m.steps):
        _text(img, step[:12], (LEFT + j * CELL_W + CELL_W // 2, TOP - 12), 0.42, centre=True)
    for i, c in enumerate(m.classes):
        y0 = TOP + i * CELL_H
        _text(img, c[:18], (10, y0 + CELL_H // 2 + 5), 0.45)
        for j in range(n_s):
            x0 = LEFT + j * CELL_W
            v = m.values[i, j]
            fill = LIGHT if math.isnan(v) else _colour(v)
            cv2.rectangle(img, (x0, y0), (x0 + CELL_W - 2, y0 + CELL_H - 2), fill, -1)
            label = "n/a" if math.isnan(v) else f"{100 * v:.1f}"
            ink = GREY if math.isnan(v) else (BLACK if v > 0.6 else WHITE)
            _text(img, label, (x0 + CELL_W // 2, y0 + CELL_H // 2), 0.45, ink, centre=True)
    # colour bar
    bx = LEFT + n_s * CELL_W + 20
    for k in range(grid_bottom - TOP):
        cv2.line(img, (bx, grid_bottom - k), (bx + 14, grid_bottom - k), _colour(k / max(grid_bottom - TOP - 1, 1)))
    _text(img, "100", (bx + 18, TOP + 8), 0.38)
    _text(img, "0", (bx + 18, grid_bottom), 0.38)
    # line chart
    cy0, cy1 = grid_bottom + 40, grid_bottom + 40 + CHART_H
    cx0, cx1 = LEFT, LEFT + n_s * CELL_W
    cv2.rectangle(img, (cx0, cy0), (cx1, cy1), GREY, 1)
    top_v = max(0.05, float(np.nanmax(m.values)) if np.isfinite(m.values).any() else 1.0)
    top_v = min(1.0, math.ceil(top_v * 10) / 10)
    for q in range(5):
        v = top_v * q / 4
        y = int(round(cy1 - (cy1 - cy0) * q / 4))
        cv2.line(img, (cx0, y), (cx1, y), LIGHT, 1)
        _text(img, f"{100 * v:.0f}", (cx0 - 34, y + 4), 0.38, GREY)

    def pt(j: int, v: float) -> tuple[int, int]:
        x = cx0 + j * CELL_W + CELL_W // 2
        return x, int(round(cy1 - (cy1 - cy0) * v / top_v))

    for i, c in enumerate(m.classes):
        col = LINE_COLOURS[i % len(LINE_COLOURS)]
        prev = None
        for j in range(n_s):
            v = m.values[i, j]
            if math.isnan(v):
                prev = None
                continue
            p = pt(j, v)
            if prev is not None:
                cv2.line(img, prev, p, col, 2, cv2.LINE_AA)
            cv2.circle(img, p, 4, col, -1, cv2.LINE_AA)
            prev = p
        lx, ly = 12 + (i % 3) * ((width - 24) // 3), cy1 + 30 + 20 * (i // 3)
        cv2.line(img, (lx, ly - 4), (lx + 20, ly - 4), col, 3)
        _text(img, c[:18], (lx + 26, ly), 0.42)
    return img


def write_accuracy_matrix(m: AccuracyMatrix, path: str | os.PathLike[str], base_classes: Sequence[str] | None = None,
                          title: str = "mAP_f (%) after each step") -> Path:
    """Render and write the picture as PNG (atomically)."""
    return write_picture(path, render_accuracy_matrix(m, base_classes, title), flag="--plot")
