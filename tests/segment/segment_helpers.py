"""What the segmenter tests share (a uniquely named module: `from conftest import` would find whichever
tests/*/conftest.py was imported first when several folders are collected together)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from edge_omen.segment.runtime import RUNTIMES, support

IMGSZ = (96, 160)
NAMES = ("car", "pedestrian", "truck")


@dataclass
class Tiny:
    layout: str
    path: Path
    model: torch.nn.Module


def installed_runtimes(layout: str) -> list[str]:
    return [r for r in RUNTIMES if support(r, layout) is None]  # type: ignore[arg-type]
