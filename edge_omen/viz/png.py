"""Writing a picture: a .png path whose directory exists, written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..durable import atomic_write
from ..errors import BadInput, OutputError, UsageError


def write_png(out: str | os.PathLike[str], img: np.ndarray) -> Path:
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise UsageError(f"--out must name a .png file, got {out}")
    if not out.parent.is_dir():
        raise OutputError(f"cannot write {out}: {out.parent} is not a directory")
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise BadInput(f"could not encode a {img.shape} picture as PNG")
    atomic_write(out, png.tobytes())
    return out
