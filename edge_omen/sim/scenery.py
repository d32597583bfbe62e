"""Static scenery along the roads: buildings, street lamps, trees and traffic lights (never labelled)."""

from __future__ import annotations

import math

import numpy as np

from .look import Look
from .roads import RoadMap
from .shapes import building, signal_head, street_lamp, tree
from .world import Prop

BUILDING_RANGE_M = 160.0  # from the region the ego sees
SMALL_PROP_RANGE_M = 110.0
HEIGHTS = {"suburb": (4.0, 10.0), "city": (9.0, 32.0), "industrial": (5.0, 13.0)}
FRONTAGE = {"suburb": (8.0, 16.0), "city": (12.0, 30.0), "industrial": (18.0, 40.0)}


def sample_props(rng: np.random.Generator, roadmap: RoadMap, look: Look, roi: np.ndarray) -> tuple[Prop, ...]:
    """Scenery near `roi` (M, 2): the points the ego will pass."""
    props: list[Prop] = []
    rects: list[np.ndarray] = []  # building footprints (4, 2), to keep them apart
    green = float(rng.uniform(0.0, 0.8))
    for r, road in enumerate(roadmap.roads):
        for side in (1, -1):
            props += _buildings(rng, roadmap, r, side, look, roi, rects)
            props += _kerb_props(rng, roadmap, r, side, roi, green)
    if roadmap.signal is not None:
        props += _signals(roadmap)
    return tuple(props)


def _near(roi: np.ndarray, x: float, y: float, r: float) -> bool:
    return bool((np.hypot(roi[:, 0] - x, roi[:, 1] - y) < r).any())


def _footprint(x: float, y: float, yaw: float, l: float, w: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[l, w], [-l, w], [-l, -w], [l, -w]]) / 2
    return local @ np.array([[c, s], [-s, c]]) + (x, y)


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quads (4, 2)."""
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _clear_of_roads(roadmap: RoadMap, quad: np.ndarray) -> bool:
    for road in roadmap.roads:
        s, d = road.axis.project(quad)
        inside = (s > 1.0) & (s < road.axis.length - 1.0)
        if (inside & (np.abs(d) < road.half_width + road.sidewalk_width + 0.5)).any():
            return False
    return True


def _buildings(rng: np.random.Generator, roadmap: RoadMap, r: int, side: int, look: Look, roi: np.ndarray,
               rects: list[np.ndarray]) -> list[Prop]:
    road = roadmap.roads[r]
    lo, hi = HEIGHTS[look.district]
    f_lo, f_hi = FRONTAGE[look.district]
    out = []
    s = float(rng.uniform(0.0, 10.0))
    while s < road.axis.length:
        frontage = float(rng.uniform(f_lo, f_hi))
        gap = float(rng.uniform(0.0, 4.0)) if rng.random() > 0.25 else float(rng.uniform(8.0, 20.0))
        depth = float(rng.uniform(8.0, 20.0))
        height = float(rng.uniform(lo, hi))
        setback = float(rng.uniform(0.3, 5.0))
        x, y, h = road.axis.at(s + frontage / 2, side * (road.half_width + road.sidewalk_width + setback + depth / 2))
        s += frontage + gap
        if not _near(roi, x, y, BUILDING_RANGE_M):
            continue
        quad = _footprint(x, y, h, frontage, depth)
        if not _clear_of_roads(roadmap, quad) or any(_overlap(quad, q) for q in rects):
            continue
        rects.append(quad)
        colour = look.facades[int(rng.integers(len(look.facades)))]
        floor = float(rng.uniform(2.9, 3.6))
        out.append(Prop(x, y, h, building((frontage, depth, height), colour, rng, floor), "building"))
    return out


def _kerb_props(rng: np.random.Generator, roadmap: RoadMap, r: int, side: int, roi: np.ndarray, green: float
                ) -> list[Prop]:
    road = roadmap.roads[r]
    out = []
    lamp_model = street_lamp(arm_yaw_left=True)
    s = float(rng.uniform(0.0, 30.0))
    spacing = float(rng.uniform(25.0, 40.0))
    while s < road.axis.length:
        x, y, h = road.axis.at(s, side * (road.half_width + 0.45))
        if _near(roi, x, y, SMALL_PROP_RANGE_M) and _clear_of_other_roads(roadmap, r, x, y):
            # The lamp's arm (+y in its own frame) reaches over the road.
            out.append(Prop(x, y, h if side < 0 else h + math.pi, lamp_model, "lamp"))
        s += spacing
    s = float(rng.uniform(0.0, 15.0))
    while s < road.axis.length:
        x, y, h = road.axis.at(s, side * (road.half_width + road.sidewalk_width - 0.9))
        if rng.random() < green and _near(roi, x, y, SMALL_PROP_RANGE_M) and _clear_of_other_roads(roadmap, r, x, y):
            out.append(Prop(x, y, float(rng.uniform(0, math.pi)), tree(rng), "tree"))
        s += float(rng.uniform(9.0, 20.0))
    return out


def _clear_of_other_roads(roadmap: RoadMap, r: int, x: float, y: float) -> bool:
    for i, road in enumerate(roadmap.roads):
        if i == r:
            continue
        _, d = road.axis.project(np.array([[x, y]]))
        if abs(float(d[0])) < road.half_width + road.sidewalk_width + 1.0:
            return False
    return True


def _signals(roadmap: RoadMap) -> list[Prop]:
    """One signal head per approach, at the kerb by the stop line, facing the traffic it stops."""
    out = []
    for route in roadmap.routes:
        if route.turn != "straight" or route.stop_s is None or route.signal is None:
            continue
        road = roadmap.roads[route.road]
        if route.lane != road.lanes - 1:
            continue
        x, y, h = route.path.at(route.stop_s, -(road.half_width - (route.lane + 0.5) * road.lane_width) - 0.5)
        out.append(Prop(x, y, h + math.pi, signal_head(route.signal), "signal"))
    return out
