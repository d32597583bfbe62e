"""Fitting camera images to one size, with their intrinsics.

The paper feeds nuScenes' 1600x900 images to the model as 704x256: scaled to the target width
(1600x900 -> 704x396) and cropped to the target height from the top, keeping the bottom (the road; the
sky goes), as BEVDet and SparseDrive crop at test time. In general: scale by the factor that covers
the target in both directions, then crop the excess height from the top and the excess width equally
from both sides. Intrinsics follow with OpenCV's pixel-centre convention (pixel centres at integers;
a resize by s maps u to s * (u + 0.5) - 0.5), so a point projects onto the same image content before
and after. `native` keeps every image as it is, byte for byte.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import cv2
import numpy as np

from ...errors import BadInput, UsageError

DEFAULT_SIZE = "704x256"  # the paper's model input for nuScenes (width x height)
JPEG_QUALITY = 90
_SIZE = re.compile(r"^(\d+)x(\d+)$")


@dataclass(frozen=True)
class ImageFit:
    """Target size (None = native) and what it did to one image size."""

    width: int | None
    height: int | None
    jpeg_quality: int = JPEG_QUALITY

    @classmethod
    def parse(cls, text: str, jpeg_quality: int = JPEG_QUALITY) -> ImageFit:
        if text == "native":
            return cls(None, None, jpeg_quality)
        m = _SIZE.match(text.strip())
        if not m or int(m.group(1)) < 8 or int(m.group(2)) < 8:
            raise UsageError(f"--image-size {text!r} is not WIDTHxHEIGHT (at least 8x8) or 'native'",
                             f"e.g. {DEFAULT_SIZE} (the paper's) or 256x96 (the simulated rig's)")
        if not 1 <= jpeg_quality <= 100:
            raise UsageError(f"--jpeg-quality {jpeg_quality} is not in 1..100")
        return cls(int(m.group(1)), int(m.group(2)), jpeg_quality)

    def describe(self) -> str:
        return "native" if self.width is None else f"{self.width}x{self.height}"

    def plan(self, width: int, height: int) -> tuple[int, int, int, int]:
        """-> (scaled width, scaled height, crop x, crop y) for a width x height image."""
        if self.width is None or self.height is None:
            return width, height, 0, 0
        s = max(self.width / width, self.height / height)
        sw, sh = max(self.width, round(width * s)), max(self.height, round(height * s))
        return sw, sh, (sw - self.width) // 2, sh - self.height

    def intrinsics(self, k: np.ndarray, width: int, height: int) -> np.ndarray:
        """The 3x3 K of the fitted image."""
        sw, sh, cx, cy = self.plan(width, height)
        sx, sy = sw / width, sh / height
        a = np.array([[sx, 0.0, 0.5 * (sx - 1) - cx], [0.0, sy, 0.5 * (sy - 1) - cy], [0.0, 0.0, 1.0]])
        return a @ np.asarray(k, dtype=np.float64)

    def apply(self, jpeg: bytes, width: int, height: int, where: str) -> bytes:
        """JPEG of a width x height image -> JPEG at the target size (the same bytes when native or equal)."""
        if self.width is None or (self.width, self.height) == (width, height):
            return jpeg
        sw, sh, cx, cy = self.plan(width, height)
        reduce = 2 ** max(0, min(3, int(math.floor(math.log2(width / sw)))))  # decode smaller: faster
        flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), flag)
        if img is None:
            raise BadInput(f"{where}: image is not a decodable JPEG")
        if img.shape[1] * reduce < width - reduce or img.shape[0] * reduce < height - reduce:
            raise BadInput(f"{where}: image is {img.shape[1] * reduce}x{img.shape[0] * reduce}, "
                           f"its sample_data says {width}x{height}")
        if img.shape[:2] != (sh, sw):
            shrink = img.shape[1] > sw
            img = cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        img = img[cy:cy + self.height, cx:cx + self.width]  # type: ignore[operator]
        ok, out = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise BadInput(f"{where}: could not encode the fitted image")
        return out.tobytes()
