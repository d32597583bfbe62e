"""What each object looks like: a few coloured boxes ("parts") and flat panels (lights, windows).

A model is in the object's own frame (x forward, y left, z up, origin on the ground under the box
centre) and always fits inside the object's labelled box. Every labelled model has a solid part that
contains the box centre, so the centre of a visible box lands on the object in the images (the
geometry test relies on it). Parts are drawn in `layer` order (lower layers are lower on the object,
so a later layer is never hidden by an earlier one from a camera above them); panels sit on a part's
face and are drawn only when that face looks at the camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .classes import CLASSES, BGR

TYRE: BGR = (28, 28, 30)
GLASS: BGR = (72, 58, 46)
HEADLIGHT: BGR = (210, 235, 245)
TAILLIGHT: BGR = (35, 30, 190)
SKIN: tuple[BGR, ...] = ((150, 185, 225), (110, 150, 200), (70, 100, 150), (50, 70, 105))
HAIR: tuple[BGR, ...] = ((20, 20, 25), (40, 60, 90), (90, 140, 190), (180, 180, 180))
HELMET: tuple[BGR, ...] = ((240, 240, 240), (20, 20, 20), (0, 140, 255), (200, 60, 20), (40, 40, 220))
LIT_WINDOW: BGR = (95, 165, 205)

# Panel kinds: how a panel's colour changes with light and state.
PLAIN, LAMP, WINDOW, SIGNAL_RED, SIGNAL_AMBER, SIGNAL_GREEN = range(6)


@dataclass(frozen=True, eq=False)  # compared and hashed by identity: renderers cache per model
class Model:
    boxes: np.ndarray  # (P, 2, 3) min and max corner of each part
    colours: np.ndarray  # (P, 3) BGR
    layers: np.ndarray  # (P,) draw order within the object
    panels: np.ndarray  # (Q, 4, 3) quad corners
    normals: np.ndarray  # (Q, 3) outward normal of each panel
    panel_colours: np.ndarray  # (Q, 3) BGR
    panel_kinds: np.ndarray  # (Q,) PLAIN, LAMP, ... ; signal panels also carry `panel_groups`
    panel_groups: np.ndarray  # (Q,) signal group for SIGNAL_* panels, else -1
    lit: np.ndarray  # (Q,) bool: a window lit at night
    size: tuple[float, float, float]

    @property
    def radius(self) -> float:
        return float(np.linalg.norm(np.abs(self.boxes).max(axis=(0, 1))))

    def contains_centre(self) -> bool:
        c = np.array([0.0, 0.0, self.size[2] / 2])
        return bool(((self.boxes[:, 0] <= c) & (c <= self.boxes[:, 1])).all(axis=1).any())


class _Builder:
    def __init__(self, size: tuple[float, float, float]) -> None:
        self.size = size
        self.boxes: list[list[list[float]]] = []
        self.colours: list[BGR] = []
        self.layers: list[int] = []
        self.panels: list[tuple[list[list[float]], list[float], BGR, int, int, bool]] = []

    def box(self, x: tuple[float, float], y: tuple[float, float], z: tuple[float, float], colour: BGR,
            layer: int) -> None:
        self.boxes.append([[x[0], y[0], z[0]], [x[1], y[1], z[1]]])
        self.colours.append(colour)
        self.layers.append(layer)

    def panel(self, axis: str, at: float, a: tuple[float, float], b: tuple[float, float], colour: BGR,
              kind: int = PLAIN, group: int = -1, lit: bool = False) -> None:
        """A quad on the plane `axis` = at (e.g. "+x" at the front face), spanning a, b on the other axes."""
        sign = 1.0 if axis[0] == "+" else -1.0
        k = "xyz".index(axis[1])
        at += sign * 0.02  # just proud of the face it sits on
        others = [i for i in range(3) if i != k]
        quad = []
        for u, v in ((a[0], b[0]), (a[1], b[0]), (a[1], b[1]), (a[0], b[1])):
            p = [0.0, 0.0, 0.0]
            p[k], p[others[0]], p[others[1]] = at, u, v
            quad.append(p)
        n = [0.0, 0.0, 0.0]
        n[k] = sign
        self.panels.append((quad, n, colour, kind, group, lit))

    def build(self) -> Model:
        q = len(self.panels)
        return Model(
            boxes=np.array(self.boxes, np.float64).reshape(-1, 2, 3),
            colours=np.array(self.colours, np.float64).reshape(-1, 3),
            layers=np.array(self.layers, np.int32),
            panels=np.array([p[0] for p in self.panels], np.float64).reshape(q, 4, 3),
            normals=np.array([p[1] for p in self.panels], np.float64).reshape(q, 3),
            panel_colours=np.array([p[2] for p in self.panels], np.float64).reshape(q, 3),
            panel_kinds=np.array([p[3] for p in self.panels], np.int32),
            panel_groups=np.array([p[4] for p in self.panels], np.int32),
            lit=np.array([p[5] for p in self.panels], bool),
            size=self.size,
        )


def _pick(rng: np.random.Generator, options: tuple[BGR, ...]) -> BGR:
    return options[int(rng.integers(len(options)))]


def _shade(c: BGR, f: float) -> BGR:
    return (min(int(c[0] * f), 255), min(int(c[1] * f), 255), min(int(c[2] * f), 255))


def _lights(b: _Builder, front: float, rear: float, half_w: float, z: tuple[float, float]) -> None:
    for side in (1, -1):
        y = (side * 0.55 * half_w, side * 0.88 * half_w)
        b.panel("+x", front, (min(y), max(y)), z, HEADLIGHT, LAMP)
        b.panel("-x", rear, (min(y), max(y)), z, TAILLIGHT, LAMP)


def _wheels(b: _Builder, xs: list[float], diameter: float, y_out: float, y_in: float) -> None:
    for x in xs:
        for side in (1, -1):
            y = (side * y_in, side * y_out)
            b.box((x - diameter / 2, x + diameter / 2), (min(y), max(y)), (0.0, diameter), TYRE, 0)


def _person(b: _Builder, rng: np.random.Generator, x0: float, z0: float, h: float, half_w: float,
            layer: int, seated: bool = False) -> None:
    """A standing (or riding) person from height z0 to h, centred at x0."""
    clothes = CLASSES["pedestrian"].palette
    shirt, pants = _pick(rng, clothes), _pick(rng, clothes)
    hip = z0 + (h - z0) * (0.30 if seated else 0.47)
    shoulder = z0 + (h - z0) * 0.80
    neck = z0 + (h - z0) * 0.83
    b.box((x0 - 0.12, x0 + 0.12), (-0.55 * half_w, 0.55 * half_w), (z0, hip), pants, layer)
    b.box((x0 - 0.13, x0 + 0.13), (-0.66 * half_w, 0.66 * half_w), (hip, shoulder), shirt, layer + 1)
    b.box((x0 - 0.09, x0 + 0.09), (0.66 * half_w, 0.92 * half_w), (hip + 0.05, shoulder), _shade(shirt, 0.8), layer + 1)
    b.box((x0 - 0.09, x0 + 0.09), (-0.92 * half_w, -0.66 * half_w), (hip + 0.05, shoulder), _shade(shirt, 0.8),
          layer + 1)
    b.box((x0 - 0.1, x0 + 0.1), (-0.09, 0.09), (neck, h - 0.04), _pick(rng, SKIN), layer + 2)
    b.box((x0 - 0.11, x0 + 0.1), (-0.1, 0.1), (h - 0.06, h), _pick(rng, HAIR), layer + 3)


def _rider(b: _Builder, rng: np.random.Generator, x0: float, z0: float, h: float, half_w: float, layer: int) -> None:
    """A rider with a helmet (motorcycle, bicycle, scooter)."""
    clothes = CLASSES["pedestrian"].palette
    jacket, pants = _pick(rng, clothes), _pick(rng, clothes)
    hip = z0 + (h - z0) * 0.4
    shoulder = h - 0.32
    b.box((x0 - 0.14, x0 + 0.14), (-0.55 * half_w, 0.55 * half_w), (z0, hip), pants, layer)
    b.box((x0 - 0.15, x0 + 0.13), (-0.75 * half_w, 0.75 * half_w), (hip, shoulder), jacket, layer + 1)
    b.box((x0 - 0.12, x0 + 0.14), (-0.13, 0.13), (shoulder + 0.02, h), _pick(rng, HELMET), layer + 2)


def model_for(label: str, size: tuple[float, float, float], rng: np.random.Generator, ridden: bool = True,
              tractor: bool = False) -> Model:
    """The appearance of one object of class `label` with box size (length, width, height).

    `ridden`: a cycle with its rider (else parked, riderless); `tractor`: a truck that tows a trailer.
    """
    l, w, h = size
    hl, hw = l / 2, w / 2
    b = _Builder(size)
    paint = _pick(rng, CLASSES[label].palette)
    if label == "car":
        style = int(rng.integers(3))  # 0 saloon, 1 hatchback / SUV, 2 van
        d = min(0.68, 0.4 * h)
        _wheels(b, [0.29 * l, -0.29 * l], d, 0.49 * w, 0.49 * w - 0.24)
        belt = (0.55, 0.5, 0.45)[style] * h
        b.box((-hl, hl), (-hw, hw), (0.16 * h, belt), paint, 1)
        gx = ((-0.33, 0.2), (-0.46, 0.22), (-0.48, 0.3))[style]
        b.box((gx[0] * l, gx[1] * l), (-0.44 * w, 0.44 * w), (belt, 0.94 * h), GLASS, 2)
        b.box(((gx[0] + 0.02) * l, (gx[1] - 0.03) * l), (-0.42 * w, 0.42 * w), (0.94 * h, h), paint, 3)
        _lights(b, hl, -hl, hw, (belt - 0.13 * h, belt - 0.05 * h))
    elif label == "pedestrian":
        _person(b, rng, 0.0, 0.0, h, hw, 0)
        if rng.random() < 0.3:
            b.box((-0.26, -0.13), (-0.15, 0.15), (0.56 * h, 0.78 * h), _pick(rng, CLASSES["pedestrian"].palette), 1)
    elif label == "truck":
        cab = _pick(rng, CLASSES["truck"].palette)
        d = 0.95
        if tractor:  # a tractor unit with a sleeper cab
            _wheels(b, [hl - 1.0, -hl + 1.2, -hl + 2.4], d, 0.49 * w, 0.49 * w - 0.35)
            b.box((-hl, hl), (-0.42 * w, 0.42 * w), (0.5, 1.05), (50, 50, 55), 1)
            b.box((-0.5, hl), (-hw, hw), (0.6, h), cab, 2)
            b.panel("+x", hl, (-0.44 * w, 0.44 * w), (0.62 * h, 0.9 * h), GLASS)
        else:  # a rigid box truck (or an open tipper)
            _wheels(b, [hl - 1.0, -hl + 1.5], d, 0.49 * w, 0.49 * w - 0.35)
            b.box((-hl, hl), (-0.45 * w, 0.45 * w), (0.5, 1.0), (50, 50, 55), 1)
            b.box((hl - 2.0, hl), (-hw, hw), (0.55, 0.9 * h), cab, 2)
            b.panel("+x", hl, (-0.44 * w, 0.44 * w), (0.55 * h, 0.85 * h), GLASS)
            top = h if rng.random() < 0.75 else 0.68 * h
            b.box((-hl, hl - 2.1), (-hw, hw), (1.0, top), paint, 2)
        _lights(b, hl, -hl, hw, (0.35 * h, 0.42 * h))
    elif label == "trailer":
        _wheels(b, [-hl + 1.0, -hl + 2.0, -hl + 3.0], 0.95, 0.49 * w, 0.49 * w - 0.35)
        for side in (1, -1):
            y = (side * 0.3 * w, side * 0.36 * w)
            b.box((hl - 2.8, hl - 2.6), (min(y), max(y)), (0.0, 1.2), (60, 60, 60), 0)
        b.box((-hl, hl), (-hw, hw), (1.2, h), paint, 1)
        band = _pick(rng, CLASSES["truck"].palette)
        for axis, at in (("+y", hw), ("-y", -hw)):
            b.panel(axis, at, (-hl + 0.5, hl - 0.5), (1.3 + 0.45 * (h - 1.2), 1.3 + 0.7 * (h - 1.2)), band)
        b.panel("-x", -hl, (-0.88 * hw, -0.6 * hw), (1.3, 1.5), TAILLIGHT, LAMP)
        b.panel("-x", -hl, (0.6 * hw, 0.88 * hw), (1.3, 1.5), TAILLIGHT, LAMP)
    elif label == "bus":
        _wheels(b, [hl - 2.5, -hl + 2.8], 1.0, 0.49 * w, 0.49 * w - 0.35)
        b.box((-hl, hl), (-hw, hw), (0.3, h - 0.18), paint, 1)
        b.box((-hl + 0.6, hl - 1.5), (-0.4 * w, 0.4 * w), (h - 0.18, h), (170, 170, 170), 2)
        for axis, at in (("+y", hw), ("-y", -hw)):
            b.panel(axis, at, (-hl + 0.6, hl - 1.4), (1.35, h - 0.5), GLASS, WINDOW, lit=True)
        b.panel("+x", hl, (-0.45 * w, 0.45 * w), (1.05, h - 0.55), GLASS)
        b.panel("+x", hl, (-0.4 * w, 0.4 * w), (h - 0.48, h - 0.26), (40, 160, 250), LAMP)
        _lights(b, hl, -hl, hw, (0.45, 0.6))
    elif label == "motorcycle":
        d = 0.62
        for x in (hl - d / 2 - 0.02, -hl + d / 2 + 0.02):
            b.box((x - d / 2, x + d / 2), (-0.07, 0.07), (0.0, d), TYRE, 0)
        b.box((-0.55, 0.6), (-0.2, 0.2), (0.3, 0.85), paint, 1)
        b.box((0.45, 0.55), (-hw, hw), (0.95, 1.0), (40, 40, 40), 1)
        b.panel("+x", 0.6, (-0.08, 0.08), (0.62, 0.74), HEADLIGHT, LAMP)
        b.panel("-x", -0.55, (-0.07, 0.07), (0.7, 0.78), TAILLIGHT, LAMP)
        if ridden:
            _rider(b, rng, -0.15, 0.55, h, hw, 2)
    elif label == "bicycle":
        d = 0.68
        for x in (hl - d / 2 - 0.02, -hl + d / 2 + 0.02):
            b.box((x - d / 2, x + d / 2), (-0.03, 0.03), (0.0, d), TYRE, 0)
        b.box((-0.35, 0.4), (-0.04, 0.04), (0.32, 0.76), paint, 1)
        b.box((0.35, 0.42), (-0.28, 0.28), (0.98, 1.03), (40, 40, 40), 1)
        if ridden:
            _rider(b, rng, -0.05, 0.4, h, hw, 2)
    elif label == "scooter":
        d = 0.24
        for x in (hl - d / 2 - 0.02, -hl + d / 2 + 0.02):
            b.box((x - d / 2, x + d / 2), (-0.04, 0.04), (0.0, d), TYRE, 0)
        b.box((-hl + 0.08, hl - 0.1), (-0.08, 0.08), (0.07, 0.16), paint, 1)
        b.box((hl - 0.2, hl - 0.12), (-0.03, 0.03), (0.16, 1.02), (60, 60, 60), 1)
        b.box((hl - 0.2, hl - 0.12), (-hw, hw), (1.0, 1.05), (40, 40, 40), 1)
        if ridden:
            _rider(b, rng, -0.05, 0.16, h, hw, 2)
        else:  # a sit-down shared scooter: seat post and saddle
            b.box((-0.06, 0.06), (-0.04, 0.04), (0.16, 0.8), (60, 60, 60), 1)
            b.box((-0.18, 0.12), (-0.1, 0.1), (0.8, 0.88), paint, 2)
    else:
        raise ValueError(f"no model for class {label!r}")
    return b.build()


# --- scenery (never labelled) ---------------------------------------------------------------------


def building(size: tuple[float, float, float], colour: BGR, rng: np.random.Generator, floor_h: float) -> Model:
    l, w, h = size
    b = _Builder(size)
    b.box((-l / 2, l / 2), (-w / 2, w / 2), (0.0, h), colour, 0)
    floors = max(int(h / floor_h), 1)
    bay = float(rng.uniform(3.0, 6.0))  # width of one window bay along a facade
    for axis, at, span in (("+x", l / 2, w), ("-x", -l / 2, w), ("+y", w / 2, l), ("-y", -w / 2, l)):
        bays = max(int((span - 1.0) / bay), 1)
        edges = np.linspace(-span / 2 + 0.6, span / 2 - 0.6, bays + 1)
        for f in range(floors):
            z0 = f * floor_h + 0.9
            z1 = z0 + 0.45 * floor_h
            if z1 > h - 0.4:
                break
            for a, c in zip(edges[:-1], edges[1:]):
                b.panel(axis, at, (a + 0.35, c - 0.35), (z0, z1), GLASS, WINDOW, lit=bool(rng.random() < 0.3))
    return b.build()


def street_lamp(arm_yaw_left: bool) -> Model:
    """A lamp post whose arm reaches over the road (+y when `arm_yaw_left`)."""
    b = _Builder((0.4, 0.4, 7.0))
    b.box((-0.1, 0.1), (-0.1, 0.1), (0.0, 7.0), (95, 95, 100), 0)
    arm, lamp = ((0.0, 1.6), (0.9, 1.6)) if arm_yaw_left else ((-1.6, 0.0), (-1.6, -0.9))
    b.box((-0.08, 0.08), arm, (6.8, 7.0), (95, 95, 100), 1)
    b.panel("-z", 6.8, (-0.12, 0.12), lamp, (200, 240, 255), LAMP)
    return b.build()


def tree(rng: np.random.Generator) -> Model:
    crown = float(rng.uniform(2.2, 4.0))
    top = float(rng.uniform(5.0, 8.0))
    greens = ((40, 110, 50), (30, 90, 60), (50, 130, 80), (40, 100, 100))
    g = _pick(rng, greens)
    b = _Builder((crown, crown, top))
    b.box((-0.15, 0.15), (-0.15, 0.15), (0.0, 2.4), (40, 60, 90), 0)
    b.box((-crown / 2, crown / 2), (-crown / 2, crown / 2), (2.2, top - 1.0), g, 1)
    b.box((-crown / 3, crown / 3), (-crown / 3, crown / 3), (top - 1.0, top), _shade(g, 1.15), 2)
    return b.build()


def signal_head(group: int) -> Model:
    """A traffic light facing +x (towards the traffic it governs), lamps lit by the phase of `group`."""
    b = _Builder((0.4, 0.4, 4.2))
    b.box((-0.1, 0.1), (-0.1, 0.1), (0.0, 3.1), (50, 50, 50), 0)
    b.box((-0.15, 0.15), (-0.17, 0.17), (3.1, 4.2), (30, 30, 30), 1)
    for kind, z in ((SIGNAL_RED, 3.85), (SIGNAL_AMBER, 3.55), (SIGNAL_GREEN, 3.25)):
        b.panel("+x", 0.15, (-0.1, 0.1), (z - 0.1, z + 0.1), (40, 40, 40), kind, group)
    return b.build()
