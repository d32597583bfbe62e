"""Writing a picture: a .png (or, where size matters, a .jpg) whose directory exists, written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..durable import atomic_write
from ..errors import BadInput, OutputError, UsageError

JPEG_QUALITY = 90


def write_picture(out: str | os.PathLike[str], img: np.ndarray, formats: tuple[str, ...] = (".png",)) -> Path:
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in formats:
        raise UsageError(f"--out must name a {' or '.join(formats)} file, got {out}")
    if not out.parent.is_dir():
        raise OutputError(f"cannot write {out}: {out.parent} is not a directory")
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if suffix in (".jpg", ".jpeg") else []
    ok, data = cv2.imencode(suffix, img, params)
    if not ok:
        raise BadInput(f"could not encode a {img.shape} picture as {suffix}")
    atomic_write(out, data.tobytes())
    return out
