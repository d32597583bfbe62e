"""Writing a picture: a .png (or, where size matters, a .jpg) whose directory exists, written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..durable import atomic_write
from ..errors import BadInput, OutputError, UsageError

JPEG_QUALITY = 90


def check_picture_target(out: str | os.PathLike[str], flag: str = "--out", formats: tuple[str, ...] = (".png",)) -> Path:
    """Refuse a picture name of another format, or in a folder that is not there (call it before the
    work that makes the picture, too)."""
    out = Path(out)
    if out.suffix.lower() not in formats:
        raise UsageError(f"{flag} must name a {' or '.join(formats)} file, got {out}")
    if not out.parent.is_dir():
        raise OutputError(f"cannot write {out}: {out.parent} is not a directory")
    return out


def write_picture(out: str | os.PathLike[str], img: np.ndarray, formats: tuple[str, ...] = (".png",),
                  flag: str = "--out") -> Path:
    out = check_picture_target(out, flag, formats)
    suffix = out.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if suffix in (".jpg", ".jpeg") else []
    ok, data = cv2.imencode(suffix, img, params)
    if not ok:
        raise BadInput(f"could not encode a {img.shape} picture as {suffix}")
    atomic_write(out, data.tobytes())
    return out
