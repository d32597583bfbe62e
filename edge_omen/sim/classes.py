"""The object classes of the simulated world: sizes, frequencies, motion mix and colour palettes.

Sizes are nuScenes means (length, width, height in metres); frequencies are nuScenes-like but flattened
for the rare classes, so that a small dataset still holds a few hundred boxes of each. Palettes are
BGR (OpenCV order) and chosen so classes differ in colour as well as shape. The map onto av2's
categories (whose class speeds set the motion-profile thresholds) lives in edge_omen/metrics/classes.py.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import UsageError

BGR = tuple[int, int, int]


@dataclass(frozen=True)
class ClassSpec:
    name: str
    frequency: float  # share of sampled objects
    size: tuple[float, float, float]  # mean length, width, height (m)
    size_jitter: float  # relative standard deviation of each dimension
    moving_share: float  # share of objects of this class that move (the rest park or stand)
    speed: tuple[float, float]  # desired speed range when moving (m/s)
    palette: tuple[BGR, ...]  # main body / clothing colours


CAR_PAINT: tuple[BGR, ...] = (
    (235, 235, 235), (190, 190, 195), (40, 40, 42), (30, 30, 170), (150, 80, 20), (110, 110, 115),
    (60, 110, 40), (30, 140, 220), (120, 40, 90), (200, 170, 120),
)

CLASSES: dict[str, ClassSpec] = {c.name: c for c in (
    ClassSpec("car", 0.45, (4.63, 1.96, 1.74), 0.08, 0.55, (6.0, 13.0), CAR_PAINT),
    ClassSpec("pedestrian", 0.25, (0.73, 0.67, 1.77), 0.07, 0.75, (0.9, 1.7),
              ((40, 40, 160), (160, 60, 30), (60, 160, 60), (30, 30, 30), (200, 200, 200), (40, 160, 220),
               (140, 40, 120), (90, 70, 50))),
    ClassSpec("truck", 0.08, (6.93, 2.51, 2.84), 0.10, 0.55, (5.0, 10.0),
              ((240, 240, 240), (30, 90, 220), (40, 40, 180), (170, 110, 40), (30, 170, 240))),
    ClassSpec("trailer", 0.04, (12.3, 2.90, 3.87), 0.08, 0.5, (5.0, 10.0),
              ((225, 225, 225), (40, 60, 150), (140, 90, 40), (50, 120, 60), (80, 80, 80))),
    ClassSpec("bus", 0.03, (10.9, 2.94, 3.47), 0.05, 0.8, (5.0, 9.0),
              ((20, 200, 240), (40, 40, 200), (170, 100, 20), (60, 150, 40))),
    ClassSpec("motorcycle", 0.05, (2.11, 0.77, 1.47), 0.07, 0.7, (7.0, 14.0),
              ((20, 20, 20), (30, 30, 200), (200, 120, 20), (230, 230, 230))),
    ClassSpec("bicycle", 0.05, (1.70, 0.60, 1.70), 0.05, 0.6, (3.0, 6.0),
              ((40, 200, 40), (220, 120, 30), (30, 200, 230), (200, 50, 200))),
    ClassSpec("scooter", 0.05, (1.15, 0.55, 1.80), 0.05, 0.65, (2.5, 6.0),
              ((180, 220, 60), (20, 20, 20), (40, 120, 240), (220, 220, 220))),
)}

CLASS_NAMES: tuple[str, ...] = tuple(CLASSES)
PARKED_HEIGHT = {"bicycle": 1.10, "scooter": 1.20, "motorcycle": 1.15}  # without a rider


def parse_classes(names: str | list[str] | tuple[str, ...] | None, flag: str = "--classes") -> tuple[str, ...]:
    """Validate a class list (comma-separated or repeated) and return it in the project's class order."""
    if names is None:
        return CLASS_NAMES
    items = names.split(",") if isinstance(names, str) else [p for n in names for p in n.split(",")]
    chosen = [n.strip().lower() for n in items if n.strip()]
    unknown = sorted(set(chosen) - set(CLASSES))
    if unknown:
        raise UsageError(f"{flag}: unknown class {', '.join(unknown)}", f"known classes: {', '.join(CLASS_NAMES)}")
    if not chosen:
        raise UsageError(f"{flag} names no class", f"known classes: {', '.join(CLASS_NAMES)}")
    return tuple(n for n in CLASS_NAMES if n in chosen)
