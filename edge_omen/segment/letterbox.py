"""Ultralytics' letterbox, by hand, and its inverse for boxes.

Exactly `ultralytics.data.augment.LetterBox(new_shape, auto=False, scaleup=True, center=True)`:
r = min(H/h0, W/w0); nw, nh = round(w0·r), round(h0·r); dw, dh = (W−nw)/2, (H−nh)/2;
top, bottom = round(dh−0.1), round(dh+0.1) (left/right likewise); INTER_LINEAR resize; pad 114.
Python's round() (half to even) is the one Ultralytics uses. Not OpenCV's built-in letterbox: in
OpenCV 4.14 it differs for non-square sizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PAD_VALUE = 114


@dataclass(frozen=True)
class Letterbox:
    """How one image was placed into the model input."""

    src_hw: tuple[int, int]  # (h0, w0) of the camera image
    dst_hw: tuple[int, int]  # (H, W) of the model input
    r: float  # resize gain
    new_hw: tuple[int, int]  # (nh, nw) of the resized image inside the input
    top: int
    left: int

    @classmethod
    def fit(cls, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> Letterbox:
        (h0, w0), (h, w) = src_hw, dst_hw
        if h0 < 1 or w0 < 1:
            raise ValueError(f"empty image {src_hw}")
        r = min(h / h0, w / w0)
        nw, nh = round(w0 * r), round(h0 * r)
        dw, dh = (w - nw) / 2, (h - nh) / 2
        return cls((h0, w0), (h, w), r, (nh, nw), round(dh - 0.1), round(dw - 0.1))

    def boxes_to_source(self, boxes: np.ndarray) -> np.ndarray:
        """(K, 4) x1, y1, x2, y2 in input pixels -> source pixels, clipped to the image
        (Ultralytics' scale_boxes: subtract the pad, divide by the gain, clip)."""
        out = boxes.astype(np.float64, copy=True)
        out[:, [0, 2]] = (out[:, [0, 2]] - self.left) / self.r
        out[:, [1, 3]] = (out[:, [1, 3]] - self.top) / self.r
        out[:, [0, 2]] = out[:, [0, 2]].clip(0, self.src_hw[1])
        out[:, [1, 3]] = out[:, [1, 3]].clip(0, self.src_hw[0])
        return out


def letterbox(img: np.ndarray, dst_hw: tuple[int, int]) -> tuple[np.ndarray, Letterbox]:
    """(h0, w0, 3) uint8 -> (H, W, 3) uint8 letterboxed copy and the placement."""
    lb = Letterbox.fit(img.shape[:2], dst_hw)
    nh, nw = lb.new_hw
    if (nh, nw) != img.shape[:2]:
        img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR)
    h, w = dst_hw
    bottom, right = h - nh - lb.top, w - nw - lb.left
    out = cv2.copyMakeBorder(img, lb.top, bottom, lb.left, right, cv2.BORDER_CONSTANT,
                             value=(PAD_VALUE, PAD_VALUE, PAD_VALUE))
    return out, lb


def to_input(images_bgr: list[np.ndarray], dst_hw: tuple[int, int]) -> tuple[np.ndarray, list[Letterbox]]:
    """BGR uint8 images -> the model input (B, 3, H, W) float32 RGB in [0, 1], and each placement."""
    batch = np.empty((len(images_bgr), 3, *dst_hw), np.float32)
    boxes = []
    for i, img in enumerate(images_bgr):
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"image {i} has shape {img.shape} {img.dtype}, expected (h, w, 3) uint8 BGR")
        boxed, lb = letterbox(img, dst_hw)
        batch[i] = boxed[:, :, ::-1].transpose(2, 0, 1)  # (3, H, W) RGB
        boxes.append(lb)
    batch /= 255.0  # as Ultralytics' preprocess (a division, not a multiplication by 1/255)
    return batch, boxes
