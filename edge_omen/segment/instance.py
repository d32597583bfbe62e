"""One segmented object in one camera image: class, score, box and a boolean mask at the camera's resolution.

The mask is stored as its bounding window (`roi` at `origin`) because a mask is empty outside its
box; `mask` builds the full (H, W) array on demand, and `contains` answers the keypoint-voting
question (method.md §2) without building it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Instance:
    label: str
    score: float
    box: tuple[float, float, float, float]  # x1, y1, x2, y2 in camera pixels
    image_hw: tuple[int, int]  # (H, W) of the camera image
    origin: tuple[int, int]  # (x0, y0): where roi's top-left pixel lies in the camera image
    roi: np.ndarray  # bool (h, w); every pixel outside this window is False

    @property
    def mask(self) -> np.ndarray:
        """bool (H, W) at the camera's resolution."""
        full = np.zeros(self.image_hw, bool)
        x0, y0 = self.origin
        full[y0:y0 + self.roi.shape[0], x0:x0 + self.roi.shape[1]] = self.roi
        return full

    @property
    def area(self) -> int:
        return int(self.roi.sum())

    def contains(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates (u right, v down; pixel (i, j) covers [i, i+1) x [j, j+1)) -> (N,) bool.
        Points outside the image or not finite are not inside."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        ok = np.isfinite(uv).all(1)
        cols = np.floor(np.where(ok, uv[:, 0], -1.0)).astype(np.int64) - self.origin[0]
        rows = np.floor(np.where(ok, uv[:, 1], -1.0)).astype(np.int64) - self.origin[1]
        h, w = self.roi.shape
        inside = ok & (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
        out = np.zeros(len(uv), bool)
        out[inside] = self.roi[rows[inside], cols[inside]]
        return out

    def to_dict(self) -> dict[str, object]:
        return {"class": self.label, "score": round(self.score, 4), "box": [round(v, 1) for v in self.box],
                "area": self.area}
