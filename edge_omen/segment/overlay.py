"""A camera image with its segmented instances drawn on it (PNG), for a person to check by eye."""

from __future__ import annotations

import cv2
import numpy as np

from .instance import Instance

ALPHA = 0.45  # mask opacity


def class_colour(name: str) -> tuple[int, int, int]:
    """A stable, saturated BGR colour per class name (the same in every picture)."""
    hue = (sum(ord(c) * 131 ** i for i, c in enumerate(name)) % 180)
    hsv = np.array([[[hue, 220, 255]]], np.uint8)
    b, g, r = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


def draw(image_bgr: np.ndarray, instances: list[Instance], title: str = "") -> np.ndarray:
    """A copy of the image with each instance's mask tinted, its box and `class score` drawn."""
    out = image_bgr.copy()
    for inst in sorted(instances, key=lambda i: i.score):  # best on top
        colour = np.array(class_colour(inst.label), np.float32)
        x0, y0 = inst.origin
        h, w = inst.roi.shape
        window = out[y0:y0 + h, x0:x0 + w]
        sel = inst.roi
        window[sel] = (window[sel] * (1 - ALPHA) + colour * ALPHA).astype(np.uint8)
        x1, y1, x2, y2 = (int(round(v)) for v in inst.box)
        c = tuple(int(v) for v in colour)
        cv2.rectangle(out, (x1, y1), (x2, y2), c, 1)
        cv2.putText(out, f"{inst.label} {inst.score:.2f}", (x1, max(y1 - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    c, 1, cv2.LINE_AA)
    if title:
        cv2.putText(out, title, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def encode_png(image_bgr: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image_bgr)
    if not ok:
        raise ValueError("PNG encoding failed")
    return data.tobytes()
