"""Road layouts: a straight street, a curve, and a signalised four-way intersection.

A layout gives the drivable routes (lanes joined through the junction by turn connectors), the
walkways (pavement centre lines and crosswalks), the kerb parking slots and the signal plan. Traffic
drives on the right. Everything is in the map frame, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from ..sequence.records import Lane, LaneKind, LaneMap
from .paths import Path, arc, bezier, join, line

Layout = Literal["straight", "curve", "intersection"]
LAYOUTS: tuple[Layout, ...] = ("straight", "curve", "intersection")
LAYOUT_SHARE = (0.35, 0.25, 0.40)

ROAD_HALF_LENGTH_M = 260.0
SLOT_LENGTH_M = 6.0  # one kerb parking slot
STOP_LINE_GAP_M = 0.8  # between the stop line and the crosswalk
JUNCTION_NO_PARKING_M = 14.0  # beyond the crosswalk
LANE_CHANGE_CLEAR_M = 25.0  # no lane changes this close to a stop line or just after the junction
STRAIGHT_KAPPA = 1.0 / 250.0  # slots and bus stops only where the road is about straight
MAP_TOLERANCE_M = 0.05  # how far a recorded map line may stray from the world's own path


@dataclass(frozen=True)
class Road:
    axis: Path
    lanes: int  # per direction
    lane_width: float
    parking_width: float  # 0: no kerb parking strip
    sidewalk_width: float
    centre_line: Literal["white", "yellow"]

    @property
    def half_width(self) -> float:
        """From the axis to the kerb."""
        return self.lanes * self.lane_width + self.parking_width


@dataclass(frozen=True)
class Route:
    """A way through the map that a vehicle can follow from one end to the other."""

    path: Path
    road: int
    lane: int  # 0: the lane next to the centre line
    turn: Literal["straight", "left", "right"]
    stop_s: float | None  # arc length of the stop line, where a signal governs the route
    signal: int | None  # signal group of that stop line
    change_windows: tuple[tuple[float, float], ...]  # arc-length windows where a lane change is allowed
    change_to: tuple[float, ...]  # lateral offsets of the lanes one may change into (±lane width)
    kerb_d: float  # lateral offset from this lane's centre to the kerb-side strip centre (< 0)


@dataclass(frozen=True)
class Crossing:
    s0: float  # arc length on the walkway where the carriageway starts
    s1: float
    signal: int | None  # group whose green lets pedestrians walk; None: look for a gap


@dataclass(frozen=True)
class Walkway:
    path: Path
    crossings: tuple[Crossing, ...]
    road: int  # the road whose pavement it follows, or which it crosses
    kind: Literal["pavement", "crosswalk"]
    kerb: float = 0.0  # lateral direction (±1) from a pavement's centre line towards its road


@dataclass(frozen=True)
class Slot:
    """A kerb parking slot: centre, heading (with traffic on that side), road and side."""

    x: float
    y: float
    yaw: float
    road: int
    side: int  # +1 left of the axis, -1 right
    s: float  # arc length of the slot along the road axis


@dataclass(frozen=True)
class SignalPlan:
    """Two groups (group 0: road 0, group 1: road 1) alternating green, amber, all-red."""

    green_s: float
    amber_s: float
    all_red_s: float
    offset_s: float

    @property
    def cycle_s(self) -> float:
        return 2 * (self.green_s + self.amber_s + self.all_red_s)

    def phase(self, group: int, t: float) -> Literal["green", "amber", "red"]:
        u = (t + self.offset_s + group * self.cycle_s / 2) % self.cycle_s
        if u < self.green_s:
            return "green"
        return "amber" if u < self.green_s + self.amber_s else "red"


@dataclass(frozen=True)
class RoadMap:
    layout: Layout
    roads: tuple[Road, ...]
    routes: tuple[Route, ...]
    walkways: tuple[Walkway, ...]
    slots: tuple[Slot, ...]
    signal: SignalPlan | None
    junction: tuple[float, float] | None


def sample_map(rng: np.random.Generator, layout: Layout | None = None) -> RoadMap:
    if layout is None:
        layout = LAYOUTS[int(rng.choice(len(LAYOUTS), p=LAYOUT_SHARE))]
    if layout == "intersection":
        return _intersection(rng)
    L = ROAD_HALF_LENGTH_M
    if layout == "straight":
        axis = Path(line((-L, 0.0), (L, 0.0)))
    else:
        axis = _curve_axis(rng)
    road = _road(rng, axis)
    routes = _through_routes(road, 0, stop=None)
    walkways = list(_pavements(road, 0))
    if rng.random() < 0.6:
        walkways.append(_crosswalk(road, 0, _straight_s(rng, road)))
    return RoadMap(layout, (road,), tuple(routes), tuple(walkways), _slots(road, 0, walkways, None), None, None)


# --- building blocks ------------------------------------------------------------------------------


def _road(rng: np.random.Generator, axis: Path) -> Road:
    return Road(
        axis=axis,
        lanes=int(rng.choice([1, 2], p=[0.4, 0.6])),
        lane_width=float(rng.uniform(3.2, 3.7)),
        parking_width=2.3 if rng.random() < 0.8 else 0.0,
        sidewalk_width=float(rng.uniform(2.6, 4.5)),
        centre_line="yellow" if rng.random() < 0.4 else "white",
    )


def _curve_axis(rng: np.random.Generator) -> Path:
    radius = float(rng.uniform(35.0, 120.0))
    turn = math.radians(float(rng.uniform(50.0, 110.0)))
    sign = 1.0 if rng.random() < 0.5 else -1.0
    lead = line((-ROAD_HALF_LENGTH_M, 0.0), (0.0, 0.0))
    a0 = -sign * math.pi / 2
    bend = arc((0.0, sign * radius), radius, a0, a0 + sign * turn)
    end = bend[-1]
    heading = sign * turn
    tail = line((end[0], end[1]), (end[0] + 260.0 * math.cos(heading), end[1] + 260.0 * math.sin(heading)))
    return join(lead, bend, tail)


def _lane(oriented: Path, road: Road, i: int) -> Path:
    return oriented.offset(-(i + 0.5) * road.lane_width)


def _change_targets(road: Road, i: int) -> tuple[float, ...]:
    if road.lanes < 2:
        return ()
    return (-road.lane_width,) if i == 0 else (road.lane_width,)


def _kerb_d(road: Road, i: int) -> float:
    kerb = road.lanes * road.lane_width + road.parking_width / 2 if road.parking_width else road.half_width - 1.1
    return -(kerb - (i + 0.5) * road.lane_width)


def _through_routes(road: Road, index: int, stop: float | None, signal: int | None = None,
                    junction_s: float | None = None, clear: float = 0.0) -> list[Route]:
    routes = []
    for oriented in (road.axis, road.axis.reversed()):
        for i in range(road.lanes):
            path = _lane(oriented, road, i)
            if junction_s is None:
                windows: tuple[tuple[float, float], ...] = ((20.0, path.length - 20.0),)
            else:
                windows = ((20.0, stop - LANE_CHANGE_CLEAR_M), (junction_s + clear + LANE_CHANGE_CLEAR_M,
                                                                   path.length - 20.0))
            routes.append(Route(path, index, i, "straight", stop, signal, windows, _change_targets(road, i),
                                _kerb_d(road, i)))
    return routes


def _pavements(road: Road, index: int, crossings: dict[int, tuple[Crossing, ...]] | None = None
               ) -> list[Walkway]:
    off = road.half_width + road.sidewalk_width / 2
    return [Walkway(road.axis.offset(side * off), (crossings or {}).get(side, ()), index, "pavement", -side)
            for side in (1, -1)]


def _crosswalk(road: Road, index: int, s: float) -> Walkway:
    x, y, h = road.axis.at(s)
    off = road.half_width + road.sidewalk_width / 2
    nx, ny = -math.sin(h), math.cos(h)
    path = Path(line((x - nx * off, y - ny * off), (x + nx * off, y + ny * off)))
    half = road.sidewalk_width / 2
    return Walkway(path, (Crossing(half, path.length - half, None),), index, "crosswalk")


def _straight_s(rng: np.random.Generator, road: Road) -> float:
    """An arc length on the road axis, near its middle, where the road is about straight."""
    for _ in range(50):
        s = float(rng.uniform(0.3, 0.7) * road.axis.length)
        if abs(road.axis.heading_change(s - 10.0, s + 10.0)) / 20.0 < STRAIGHT_KAPPA:
            return s
    return road.axis.length * 0.3


def _slots(road: Road, index: int, walkways: list[Walkway], keep_clear: tuple[float, float] | None
           ) -> tuple[Slot, ...]:
    """Kerb parking slots on both sides, away from crosswalks, the junction and bends."""
    if not road.parking_width:
        return ()
    crossing_s = [float(road.axis.project(w.path.at(w.path.length / 2)[:2])[0][0])
                  for w in walkways if w.kind == "crosswalk" and w.road == index]
    off = road.lanes * road.lane_width + road.parking_width / 2
    out = []
    for s in np.arange(SLOT_LENGTH_M, road.axis.length - SLOT_LENGTH_M, SLOT_LENGTH_M):
        s = float(s)
        if keep_clear and keep_clear[0] < s < keep_clear[1]:
            continue
        if any(abs(s - c) < 8.0 for c in crossing_s):
            continue
        if abs(road.axis.heading_change(s - 5.0, s + 5.0)) / 10.0 > STRAIGHT_KAPPA:
            continue
        for side in (1, -1):
            x, y, h = road.axis.at(s, side * off)
            out.append(Slot(x, y, h if side < 0 else h + math.pi, index, side, s))
    return tuple(out)


# --- the intersection -----------------------------------------------------------------------------


def _intersection(rng: np.random.Generator) -> RoadMap:
    L = ROAD_HALF_LENGTH_M
    roads = (_road(rng, Path(line((-L, 0.0), (L, 0.0)))), _road(rng, Path(line((0.0, -L), (0.0, L)))))
    signal = SignalPlan(green_s=float(rng.uniform(8.0, 14.0)), amber_s=3.0, all_red_s=1.0,
                        offset_s=float(rng.uniform(0.0, 40.0)))
    routes: list[Route] = []
    walkways: list[Walkway] = []
    slots: list[Slot] = []
    for r, road in enumerate(roads):
        other = roads[1 - r]
        stop = L - (other.half_width + other.sidewalk_width + STOP_LINE_GAP_M)
        routes += _through_routes(road, r, stop, r, junction_s=L, clear=other.half_width)
        # The pavements of this road cross the other road's carriageway at the junction, in this road's phase.
        cross = Crossing(L - other.half_width, L + other.half_width, r)
        walkways += _pavements(road, r, {1: (cross,), -1: (cross,)})
        clear = other.half_width + other.sidewalk_width + JUNCTION_NO_PARKING_M
        slots += _slots(road, r, walkways, (L - clear, L + clear))
    routes += _turns(roads, L)
    return RoadMap("intersection", roads, tuple(routes), tuple(walkways), tuple(slots), signal, (0.0, 0.0))


def _turns(roads: tuple[Road, Road], L: float) -> list[Route]:
    """Left turns from the inner lane into the inner lane, right turns from the outer into the outer."""
    out = []
    oriented = {(r, d): (road.axis if d > 0 else road.axis.reversed()) for r, road in enumerate(roads) for d in (1, -1)}
    # Approach (road, direction) -> exit (road, direction) for a right and a left turn (headings 0, pi, pi/2, -pi/2).
    exits = {(0, 1): ((1, -1), (1, 1)), (0, -1): ((1, 1), (1, -1)),
             (1, 1): ((0, 1), (0, -1)), (1, -1): ((0, -1), (0, 1))}
    for (r, d), (right, left) in exits.items():
        road = roads[r]
        other = roads[1 - r]
        stop = L - (other.half_width + other.sidewalk_width + STOP_LINE_GAP_M)
        for turn, (r2, d2) in (("right", right), ("left", left)):
            i = road.lanes - 1 if turn == "right" else 0
            exit_road = roads[r2]
            j = exit_road.lanes - 1 if turn == "right" else 0
            a = _lane(oriented[(r, d)], road, i)
            b = _lane(oriented[(r2, d2)], exit_road, j)
            sa, sb = L - other.half_width, L + road.half_width
            pa, pb = a.at(sa), b.at(sb)
            connector = bezier(pa[:2], pa[2], pb[:2], pb[2])
            path = join(a.points(0.0, sa), connector[1:-1], b.points(sb, b.length))
            exit_start = path.length - (b.length - sb)
            windows = ((exit_start + LANE_CHANGE_CLEAR_M, path.length - 20.0),)
            out.append(Route(path, r, i, turn, stop, r, windows, _change_targets(exit_road, j), _kerb_d(exit_road, j)))
    return out


def lane_map(roadmap: RoadMap) -> LaneMap:
    """The layout as an HD map would give it: every route's centre line in its driving direction, then
    every walkway's, each simplified to within MAP_TOLERANCE_M (a straight lane becomes two points)."""
    lines: list[tuple[LaneKind, Path]] = [("lane", r.path) for r in roadmap.routes]
    lines += [(w.kind, w.path) for w in roadmap.walkways]
    lanes = []
    for i, (kind, path) in enumerate(lines, start=1):
        xy = cv2.approxPolyDP(path.xy.astype(np.float32)[:, None, :], MAP_TOLERANCE_M, closed=False)[:, 0]
        lanes.append(Lane(i, kind, tuple((float(x), float(y)) for x, y in xy)))
    return LaneMap(tuple(lanes))
