"""Polylines with arc length: lanes, turn connectors and walkways of the simulated world.

Agents move along a path by arc length `s` and an optional lateral offset `d` (left positive), so
every motion model reduces to two scalars per agent. Paths are densely sampled (≤ 1 m), so linear
interpolation between vertices is accurate enough for curvature and heading.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

STEP_M = 0.5  # vertex spacing of constructed paths
LOOKAHEAD_M = 12.0  # distance over which `curvature_ahead` averages the heading change


@dataclass(frozen=True)
class Path:
    xy: np.ndarray  # (N, 2) vertices in the map frame
    s: np.ndarray = field(init=False)  # (N,) cumulative arc length
    heading: np.ndarray = field(init=False)  # (N,) unwrapped tangent direction at each vertex

    def __post_init__(self) -> None:
        xy = np.asarray(self.xy, dtype=np.float64)
        keep = np.ones(len(xy), bool)
        keep[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6
        xy = xy[keep]
        if len(xy) < 2:
            raise ValueError("a path needs two distinct points")
        seg = np.diff(xy, axis=0)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
        seg_h = np.arctan2(seg[:, 1], seg[:, 0])
        vert_h = np.concatenate([[seg_h[0]], _mid_angle(seg_h[:-1], seg_h[1:]), [seg_h[-1]]])
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "heading", np.unwrap(vert_h))
        object.__setattr__(self, "_s_list", s.tolist())
        object.__setattr__(self, "_x", xy[:, 0].tolist())
        object.__setattr__(self, "_y", xy[:, 1].tolist())
        object.__setattr__(self, "_h", self.heading.tolist())
        object.__setattr__(self, "length", float(s[-1]))
        ahead = np.minimum(s + LOOKAHEAD_M, s[-1])
        span = ahead - s
        h_ahead = np.interp(ahead, s, self.heading)
        kappa = np.where(span > 0.5, (h_ahead - self.heading) / np.maximum(span, 1e-9), 0.0)
        object.__setattr__(self, "_k", kappa.tolist())

    length: float = field(init=False)

    def _index(self, s: float) -> tuple[int, float]:
        sl = self._s_list  # type: ignore[attr-defined]
        i = min(max(bisect.bisect_right(sl, s) - 1, 0), len(sl) - 2)
        return i, min(max((s - sl[i]) / (sl[i + 1] - sl[i]), 0.0), 1.0)

    def at(self, s: float, d: float = 0.0) -> tuple[float, float, float]:
        """(x, y, heading) at arc length s (clamped to the path) and lateral offset d."""
        i, f = self._index(s)
        xs, ys, hs = self._x, self._y, self._h  # type: ignore[attr-defined]
        x = xs[i] + f * (xs[i + 1] - xs[i])
        y = ys[i] + f * (ys[i + 1] - ys[i])
        h = hs[i] + f * (hs[i + 1] - hs[i])
        if d:
            x -= d * math.sin(h)
            y += d * math.cos(h)
        return x, y, h

    def curvature_ahead(self, s: float) -> float:
        """Mean curvature (1/m, left positive) over the next `LOOKAHEAD_M` metres."""
        i, f = self._index(s)
        k = self._k  # type: ignore[attr-defined]
        return k[i] + f * (k[i + 1] - k[i])

    def heading_change(self, s0: float, s1: float) -> float:
        """Heading at s1 minus heading at s0 (radians, left positive)."""
        return self.at(s1)[2] - self.at(s0)[2]

    def points(self, s0: float, s1: float, step: float = STEP_M, d: float = 0.0) -> np.ndarray:
        """Points (M, 2) from s0 to s1 (either direction) at lateral offset d."""
        n = max(int(abs(s1 - s0) / step), 1) + 1
        ss = np.linspace(s0, s1, n)
        x = np.interp(ss, self.s, self.xy[:, 0])
        y = np.interp(ss, self.s, self.xy[:, 1])
        if d:
            h = np.interp(ss, self.s, self.heading)
            x, y = x - d * np.sin(h), y + d * np.cos(h)
        return np.stack([x, y], axis=1)

    def offset(self, d: float) -> Path:
        """The parallel path at lateral offset d (left positive)."""
        return Path(self.points(0.0, self.length, d=d))

    def reversed(self) -> Path:
        return Path(self.xy[::-1].copy())

    def sub(self, s0: float, s1: float) -> Path:
        return Path(self.points(s0, s1))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest arc length (M,) and signed lateral offset (M,) of points (M, 2).

        The nearest point is searched on the two segments beside the nearest vertex, which is exact for
        the smooth, densely sampled paths built here.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        tree = self.__dict__.get("_tree")
        if tree is None:
            tree = cKDTree(self.xy)
            object.__setattr__(self, "_tree", tree)
        _, v = tree.query(p)
        n = len(self.xy)
        best_s = np.zeros(len(p))
        best_d = np.full(len(p), np.inf)
        for j in (np.maximum(v - 1, 0), np.minimum(v, n - 2)):
            a, ab = self.xy[j], self.xy[j + 1] - self.xy[j]
            ap = p - a
            seg2 = np.maximum((ab ** 2).sum(-1), 1e-12)
            f = np.clip((ap * ab).sum(-1) / seg2, 0.0, 1.0)
            off = ap - f[:, None] * ab
            dist = np.hypot(off[:, 0], off[:, 1])
            cross = ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0]
            better = dist < np.abs(best_d)
            best_s = np.where(better, self.s[j] + f * np.sqrt(seg2), best_s)
            best_d = np.where(better, np.where(cross < 0, -dist, dist), best_d)
        return best_s, best_d


def _mid_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a + np.arctan2(np.sin(b - a), np.cos(b - a)) / 2.0


def line(p0: tuple[float, float], p1: tuple[float, float], step: float = STEP_M) -> np.ndarray:
    n = max(int(math.dist(p0, p1) / step), 1) + 1
    return np.linspace(p0, p1, n)


def arc(center: tuple[float, float], radius: float, a0: float, a1: float, step: float = STEP_M) -> np.ndarray:
    """Points on a circle from polar angle a0 to a1 (counter-clockwise if a1 > a0)."""
    n = max(int(abs(a1 - a0) * radius / step), 2) + 1
    a = np.linspace(a0, a1, n)
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], axis=1)


def bezier(p0: tuple[float, float], h0: float, p1: tuple[float, float], h1: float, step: float = STEP_M
           ) -> np.ndarray:
    """A cubic Bézier from p0 leaving along heading h0 to p1 arriving along heading h1."""
    k = 0.55 * math.dist(p0, p1)
    c0 = (p0[0] + k * math.cos(h0), p0[1] + k * math.sin(h0))
    c1 = (p1[0] - k * math.cos(h1), p1[1] - k * math.sin(h1))
    n = max(int(1.3 * math.dist(p0, p1) / step), 4) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = [np.asarray(p, dtype=np.float64)[None] for p in (p0, c0, c1, p1)]
    return (1 - t) ** 3 * pts[0] + 3 * (1 - t) ** 2 * t * pts[1] + 3 * (1 - t) * t ** 2 * pts[2] + t ** 3 * pts[3]


def join(*pieces: np.ndarray) -> Path:
    """One path through consecutive point arrays (duplicate joints are dropped)."""
    return Path(np.concatenate(pieces, axis=0))
