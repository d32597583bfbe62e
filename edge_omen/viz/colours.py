"""One colour per class (BGR), shared by every picture so a class looks the same everywhere."""

from __future__ import annotations

import zlib

BGR = tuple[int, int, int]

CLASS_COLOURS: dict[str, BGR] = {
    "car": (255, 153, 51), "pedestrian": (77, 77, 255), "truck": (26, 178, 255), "trailer": (51, 128, 178),
    "motorcycle": (230, 51, 204), "bicycle": (102, 230, 51), "bus": (51, 230, 255), "scooter": (230, 230, 26),
}
UNLABELLED: BGR = (150, 150, 150)
EGO: BGR = (245, 245, 245)


def class_colour(label: str) -> BGR:
    """The class's colour; an unknown class gets a stable colour derived from its name."""
    if label in CLASS_COLOURS:
        return CLASS_COLOURS[label]
    h = zlib.crc32(label.encode())
    return (80 + h % 170, 80 + (h >> 8) % 170, 80 + (h >> 16) % 170)
