"""The ground as one top-down texture per scene: verge, pavements, asphalt, markings, crosswalks.

Painting once per scene and looking the texture up per camera pixel (`cv2.remap` of precomputed ground
rays) makes the road cost the same whatever its layout, and gives a bird's-eye image for free.
Lighting (ambient, sun from above, street lamps at night) is baked in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .look import Look
from .paths import Path
from .roads import RoadMap
from .world import Scene

RES_M = 0.2  # metres per texture pixel
DASH_M, DASH_GAP_M = 3.0, 6.0
STRIPE_M = 0.5  # zebra stripe width (and gap)
LAMP_POOL_M = 7.0  # radius of a street lamp's light on the ground at night
SHIFT = 3  # fixed-point bits for sub-pixel drawing
TOP_LIGHT = 1.0  # a face looking straight up gets ambient × (TOP_LIGHT + sun term)


@dataclass(frozen=True)
class GroundTexture:
    image: np.ndarray  # (H, W, 3) uint8, lit
    x0: float  # map x of column 0's left edge
    y1: float  # map y of row 0's top edge
    res: float  # metres per pixel

    def pixel(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map coordinates -> texture (column, row), as float32 for cv2.remap."""
        return ((x - self.x0) / self.res).astype(np.float32), ((self.y1 - y) / self.res).astype(np.float32)


def surface_light(look: Look, normal_z: Any, sun_dot: Any) -> Any:
    """Brightness multiplier of surfaces (floats or arrays): ambient, more from above, plus direct sun."""
    return look.ambient * (0.62 + 0.38 * normal_z * TOP_LIGHT + look.sun_strength * np.maximum(sun_dot, 0.0))


def paint_ground(scene: Scene, rng: np.random.Generator) -> GroundTexture:
    x0, y0, x1, y1 = scene.bounds
    w, h = int(math.ceil((x1 - x0) / RES_M)), int(math.ceil((y1 - y0) / RES_M))
    tex = _Canvas(np.zeros((h, w, 3), np.float32), x0, y1)
    look = scene.look
    roadmap = scene.roadmap
    tex.img[:] = look.verge
    tex.noise(rng, 18.0, 8)
    for road in roadmap.roads:
        off = road.half_width + road.sidewalk_width
        tex.band(road.axis, -off, off, look.pavement)
    for road in roadmap.roads:
        tex.band(road.axis, -road.half_width - 0.15, road.half_width + 0.15, _shade(look.pavement, 1.15))
    for road in roadmap.roads:
        tex.band(road.axis, -road.half_width, road.half_width, look.asphalt)
    tex.noise(rng, 6.0, 3)
    _markings(tex, roadmap, look)
    img = tex.img * float(surface_light(look, 1.0, look.sun[2]))
    if look.dark:
        _lamp_pools(img, tex, scene)
    return GroundTexture(np.clip(img, 0, 255).astype(np.uint8), x0, y1, RES_M)


class _Canvas:
    def __init__(self, img: np.ndarray, x0: float, y1: float) -> None:
        self.img, self.x0, self.y1 = img, x0, y1

    def px(self, pts: np.ndarray) -> np.ndarray:
        u = (pts[:, 0] - self.x0) / RES_M
        v = (self.y1 - pts[:, 1]) / RES_M
        return np.round(np.stack([u, v], axis=1) * (1 << SHIFT)).astype(np.int32)

    def band(self, path: Path, d0: float, d1: float, colour: tuple[int, ...], s0: float = 0.0,
             s1: float | None = None) -> None:
        s1 = path.length if s1 is None else s1
        a = path.points(s0, s1, d=d0)
        b = path.points(s0, s1, d=d1)
        poly = self.px(np.concatenate([a, b[::-1]]))
        cv2.fillPoly(self.img, [poly], tuple(float(c) for c in colour), cv2.LINE_AA, SHIFT)

    def quad(self, pts: np.ndarray, colour: tuple[int, ...]) -> None:
        cv2.fillConvexPoly(self.img, self.px(pts), tuple(float(c) for c in colour), cv2.LINE_AA, SHIFT)

    def polys(self, polys: list[np.ndarray], colour: tuple[int, ...]) -> None:
        """Several non-overlapping polygons (map coordinates) in one call."""
        if polys:
            cv2.fillPoly(self.img, [self.px(p) for p in polys], tuple(float(c) for c in colour), cv2.LINE_AA, SHIFT)

    def noise(self, rng: np.random.Generator, strength: float, scale: int) -> None:
        """Blotchy variation (low-frequency noise upsampled), so surfaces are not flat colour."""
        h, w = self.img.shape[:2]
        small = rng.standard_normal(((h + scale - 1) // scale, (w + scale - 1) // scale), dtype=np.float32)
        fine = rng.standard_normal(((h + 1) // 2, (w + 1) // 2), dtype=np.float32)
        n = cv2.resize(small * strength, (w, h), interpolation=cv2.INTER_LINEAR)
        n += cv2.resize(fine * (strength * 0.35), (w, h), interpolation=cv2.INTER_NEAREST)
        self.img += n[..., None]


def _shade(c: tuple[int, int, int], f: float) -> tuple[int, int, int]:
    return (min(int(c[0] * f), 255), min(int(c[1] * f), 255), min(int(c[2] * f), 255))


def _outside_junction(roadmap: RoadMap, r: int, pts: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Which points of road r's markings are outside the other roads' carriageways."""
    ok = np.ones(len(pts), bool)
    for i, other in enumerate(roadmap.roads):
        if i != r:
            _, d = other.axis.project(pts)
            ok &= np.abs(d) > other.half_width + margin
    return ok


def _line(tex: _Canvas, roadmap: RoadMap, r: int, d: float, colour: tuple[int, int, int], width: float,
          dashed: bool) -> None:
    """A painted line along road r at lateral offset d, dashed or solid, interrupted in junctions."""
    road = roadmap.roads[r]
    step = 0.5
    s = np.arange(0.0, road.axis.length, step)
    on = _outside_junction(roadmap, r, road.axis.points(0.0, s[-1], step, d=d)[: len(s)], 1.0)
    if dashed:
        on &= (s % (DASH_M + DASH_GAP_M)) < DASH_M
    a = road.axis.points(0.0, s[-1], step, d=d - width / 2)[: len(s)]
    b = road.axis.points(0.0, s[-1], step, d=d + width / 2)[: len(s)]
    polys = []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    for i0, i1 in zip(edges[::2], edges[1::2]):
        i1 = min(i1, len(s) - 1)
        if i1 > i0:
            polys.append(np.concatenate([a[i0:i1 + 1], b[i0:i1 + 1][::-1]]))
    tex.polys(polys, colour)


def _markings(tex: _Canvas, roadmap: RoadMap, look: Look) -> None:
    white = look.marking
    yellow = (40, 190, 230)
    for r, road in enumerate(roadmap.roads):
        if road.centre_line == "yellow":
            for d in (-0.12, 0.12):
                _line(tex, roadmap, r, d, yellow, 0.12, dashed=False)
        else:
            _line(tex, roadmap, r, 0.0, white, 0.15, dashed=road.lanes == 1)
        for side in (1, -1):
            for i in range(1, road.lanes):
                _line(tex, roadmap, r, side * i * road.lane_width, white, 0.13, dashed=True)
            _line(tex, roadmap, r, side * (road.lanes * road.lane_width + 0.1), white, 0.13,
                  dashed=bool(road.parking_width))
        _slot_ticks(tex, roadmap, r, white)
    for route in roadmap.routes:
        if route.stop_s is not None and route.turn == "straight" and route.lane == 0:
            road = roadmap.roads[route.road]
            tex.band(route.path, -(road.lanes - 0.5) * road.lane_width, 0.5 * road.lane_width - 0.1, white,
                     route.stop_s - 0.25, route.stop_s + 0.25)
    for w in roadmap.walkways:
        for c in w.crossings:
            _zebra(tex, w.path, c.s0, c.s1, roadmap.roads[w.road].sidewalk_width * 0.9, white)


def _slot_ticks(tex: _Canvas, roadmap: RoadMap, r: int, colour: tuple[int, int, int]) -> None:
    road = roadmap.roads[r]
    inner = road.lanes * road.lane_width
    polys = []
    for slot in (s for s in roadmap.slots if s.road == r):
        for edge in (-3.0, 3.0):
            x, y, h = road.axis.at(slot.s + edge)
            ux, uy = math.cos(h) * 0.06, math.sin(h) * 0.06  # half the tick's width along the road
            nx, ny = -math.sin(h) * slot.side, math.cos(h) * slot.side
            p0 = (x + nx * inner, y + ny * inner)
            p1 = (x + nx * road.half_width, y + ny * road.half_width)
            polys.append(np.array([(p0[0] - ux, p0[1] - uy), (p1[0] - ux, p1[1] - uy),
                                   (p1[0] + ux, p1[1] + uy), (p0[0] + ux, p0[1] + uy)]))
    tex.polys(polys, _shade(colour, 0.9))


def _zebra(tex: _Canvas, path: Path, s0: float, s1: float, band: float, colour: tuple[int, int, int]) -> None:
    s = s0 + STRIPE_M / 2
    while s + STRIPE_M / 2 <= s1:
        tex.band(path, -band / 2, band / 2, colour, s - STRIPE_M / 2, s + STRIPE_M / 2)
        s += 2 * STRIPE_M


def _lamp_pools(img: np.ndarray, tex: _Canvas, scene: Scene) -> None:
    """Warm light on the ground under each street lamp head."""
    h, w = img.shape[:2]
    r = int(LAMP_POOL_M / RES_M)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    pool = np.exp(-(xx ** 2 + yy ** 2) / (2 * (r / 2.2) ** 2)).astype(np.float32)[..., None] * \
        np.array([45.0, 70.0, 85.0], np.float32)
    for p in scene.props:
        if p.kind != "lamp":
            continue
        head = 1.25  # the lamp head hangs this far out along the arm (+y in the lamp's frame)
        x, y = p.x - head * math.sin(p.yaw), p.y + head * math.cos(p.yaw)
        cu, cv = int((x - tex.x0) / RES_M), int((tex.y1 - y) / RES_M)
        u0, u1, v0, v1 = max(cu - r, 0), min(cu + r + 1, w), max(cv - r, 0), min(cv + r + 1, h)
        if u0 >= u1 or v0 >= v1:
            continue
        img[v0:v1, u0:u1] += pool[v0 - (cv - r):v1 - (cv - r), u0 - (cu - r):u1 - (cu - r)]
