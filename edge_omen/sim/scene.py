"""Sampling a world: the road map, the look, the ego and its plan, scenery, and a population of agents.

The population is drawn class first (nuScenes-like frequencies, `classes.py`), then a behaviour for the
class, then a place that suits the behaviour: kerb slots for parked vehicles, lanes for drivers,
pavements for pedestrians and parked cycles. A scene-level density and "how much moves" factor spread
scenes from a quiet street of parked cars to dense moving traffic. Traffic keeps flowing in from
beyond the ego's range while the world runs (`Population.inflow`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .agents import Agent, Driver, Parked, Towed, Walker
from .classes import CLASS_NAMES, CLASSES, PARKED_HEIGHT
from .ego import EGO_SIZE, PLAN_KINDS, PLAN_SHARE, Ego, EgoPlan, PlanKind
from .look import TimeOfDay, Weather, sample_look
from .paths import Path, join
from .roads import SLOT_LENGTH_M, Crossing, Layout, RoadMap, Route, Slot, Walkway, sample_map
from .scenery import sample_props
from .shapes import Model, model_for
from .world import Scene, World

ROI_STEP_M = 5.0
PLACE_RANGE_M = 75.0  # agents start within this distance of the ego's path
INFLOW_MIN_M, INFLOW_MAX_M = 85.0, 115.0  # new traffic appears this far from the ego
TEXTURE_MARGIN_M = 95.0
TRACTOR_SIZE = (6.2, 2.5, 3.4)
EGO_COLOUR = (200, 200, 205)
TOW_SHARE = 0.35  # moving trucks that tow a trailer
MAX_TRACK_ID = 65535  # ids fit a 16-bit instance mask


@dataclass(frozen=True)
class SceneOptions:
    """Overrides for sampling; None means "sample it"."""

    layout: Layout | None = None
    time_of_day: TimeOfDay | None = None
    weather: Weather | None = None
    ego_plan: PlanKind | None = None
    density: float | None = None  # 0 (a few objects) .. 1 (dense)
    moving: float | None = None  # multiplier on each class's moving share
    only: tuple[str, ...] = CLASS_NAMES  # classes that may appear at all
    duration_s: float = 20.0  # recorded time after the warm-up
    warmup_s: float = 3.0  # simulated before recording starts, so traffic is already moving


def sample_world(rng: np.random.Generator, options: SceneOptions = SceneOptions()) -> World:
    roadmap = sample_map(rng, options.layout)
    look = sample_look(rng, options.time_of_day, options.weather)
    ego, roi = _ego(rng, roadmap, options)
    props = sample_props(rng, roadmap, look, roi)
    x0, y0 = roi.min(axis=0) - TEXTURE_MARGIN_M
    x1, y1 = roi.max(axis=0) + TEXTURE_MARGIN_M
    ego_model = model_for("car", EGO_SIZE, np.random.default_rng(0))
    scene = Scene(roadmap, look, props, (float(x0), float(y0), float(x1), float(y1)), ego_model)
    density = float(rng.beta(1.3, 1.3)) if options.density is None else options.density
    moving = float(rng.uniform(0.3, 1.5)) if options.moving is None else options.moving
    pop = Population(np.random.default_rng(rng.integers(2**63)), roadmap, options, density, moving)
    world = World(scene, ego, [], {}, spawn=pop.inflow, t=0.0)
    pop.populate(world, roi)
    return world


# --- the ego --------------------------------------------------------------------------------------


def _ego(rng: np.random.Generator, roadmap: RoadMap, options: SceneOptions) -> tuple[Ego, np.ndarray]:
    total = options.warmup_s + options.duration_s
    kinds = PLAN_KINDS if roadmap.layout != "intersection" else ("drive", "parked")
    share = np.array([PLAN_SHARE[PLAN_KINDS.index(k)] for k in kinds])
    kind = options.ego_plan or kinds[int(rng.choice(len(kinds), p=share / share.sum()))]
    v_des = float(rng.uniform(8.0, 12.5))
    travel = v_des * total
    kerb_needed = kind != "drive"
    if roadmap.layout == "intersection":
        approach = [r for r in roadmap.routes if r.road == 0 and r.path.xy[0, 0] < 0]
        if kerb_needed:
            approach = [r for r in approach if r.turn == "straight" and r.lane == roadmap.roads[0].lanes - 1]
            route = approach[0]
        else:
            turn = ("straight", "left", "right")[int(rng.choice(3, p=[0.5, 0.25, 0.25]))]
            route = [r for r in approach if r.turn == turn][int(rng.integers(1 if turn != "straight" else
                                                                            roadmap.roads[0].lanes))]
        junction_s = float(route.path.project(np.array([roadmap.junction]))[0][0])
        ahead = float(rng.uniform(50.0, 90.0)) if kind == "parked" else travel * float(rng.uniform(0.3, 0.6))
        s0 = junction_s - ahead
    else:
        road = roadmap.roads[0]
        lanes = [r for r in roadmap.routes if not kerb_needed or r.lane == road.lanes - 1]
        route = lanes[int(rng.integers(len(lanes)))]
        if roadmap.layout == "curve":
            bend = np.flatnonzero(np.abs(np.diff(route.path.heading)) > 1e-4)
            s_bend = float(route.path.s[bend[0]])
            s0 = max(30.0, s_bend - travel * float(rng.uniform(0.15, 0.6)))
        else:
            s0 = float(rng.uniform(40.0, max(41.0, route.path.length - travel - 40.0)))
    switch = options.warmup_s + options.duration_s * float(rng.uniform(0.25, 0.6))
    plan = EgoPlan(kind, switch if kind in ("park_then_drive", "drive_then_park") else math.inf,
                   charging=bool(rng.random() < 0.5), soc=float(rng.uniform(25.0, 90.0)))
    ego = Ego(track_id=0, label="ego", size=EGO_SIZE, route=route, s=s0, v=v_des * 0.8, v_des=v_des,
              accel=float(rng.uniform(1.2, 2.0)), decel=2.5, plan=plan, kerb_d=route.kerb_d)
    end = s0 if kind == "parked" else min(s0 + travel, route.path.length)
    roi = route.path.points(s0, max(end, s0 + 1.0), step=ROI_STEP_M)
    return ego, roi


# --- the population -------------------------------------------------------------------------------


class Population:
    """Places agents of the allowed classes, at the start (`populate`) and as traffic flows in (`inflow`)."""

    def __init__(self, rng: np.random.Generator, roadmap: RoadMap, options: SceneOptions, density: float,
                 moving: float) -> None:
        self.rng = rng
        self.map = roadmap
        self.options = options
        self.density = density
        self.moving = moving
        allowed = [c for c in CLASS_NAMES if c in options.only]
        freq = np.array([CLASSES[c].frequency for c in allowed])
        self.classes = allowed
        self.freq = freq / freq.sum()
        vehicle = [c for c in allowed if c in ("car", "truck", "bus", "motorcycle", "bicycle")]
        vf = np.array([CLASSES[c].frequency for c in vehicle])
        self.inflow_classes = vehicle
        self.inflow_freq = vf / vf.sum() if len(vehicle) else vf
        self.used_slots: set[int] = set()
        self.world: World | None = None

    # --- entry points ---------------------------------------------------------------------------

    def populate(self, world: World, roi: np.ndarray) -> None:
        self.world = world
        self.roi = roi
        self._reserve_ego_kerb(world.ego)
        count = int(round(6 + 54 * self.density))
        for _ in range(count):
            label = self.classes[int(self.rng.choice(len(self.classes), p=self.freq))]
            self._place(label, initial=True)

    def inflow(self, world: World) -> None:
        """Once a second: maybe a vehicle or pedestrian arrives from beyond the ego's range."""
        self.world = world
        ego = world.ego
        self.roi = np.array([[ego.x, ego.y]])
        if self.inflow_classes and self.rng.random() < 0.15 + 0.55 * self.density:
            label = self.inflow_classes[int(self.rng.choice(len(self.inflow_classes), p=self.inflow_freq))]
            self._driver(label, inflow=True)
        if "pedestrian" in self.classes and self.rng.random() < 0.1 + 0.3 * self.density:
            self._walker("pedestrian", crossing=False, inflow=True)

    # --- placing one object ---------------------------------------------------------------------

    def _place(self, label: str, initial: bool) -> None:
        spec = CLASSES[label]
        moves = self.rng.random() < min(max(spec.moving_share * self.moving, 0.05), 0.95)
        if label == "pedestrian":
            if not moves:
                self._standing()
            else:
                self._walker(label, crossing=self.rng.random() < 0.35, inflow=False)
        elif label in ("bicycle", "scooter"):
            if not moves:
                self._parked_cycle(label)
            elif label == "scooter" and self.rng.random() < 0.5:
                self._walker(label, crossing=False, inflow=False)
            else:
                self._driver(label, inflow=False)
        elif label == "trailer":
            if moves and "truck" in self.classes:
                self._driver("truck", inflow=False, tow=True)
            else:
                self._parked_vehicle(label)
        elif moves:
            self._driver(label, inflow=False)
        else:
            self._parked_vehicle(label)

    def _size(self, label: str, ridden: bool = True, tractor: bool = False) -> tuple[float, float, float]:
        spec = CLASSES[label]
        base = TRACTOR_SIZE if tractor else spec.size
        if not ridden and label in PARKED_HEIGHT:
            base = (base[0], base[1], PARKED_HEIGHT[label])
        z = np.clip(self.rng.normal(0.0, 1.0, 3), -2.0, 2.0)
        return tuple(float(b * (1.0 + spec.size_jitter * zi)) for b, zi in zip(base, z))  # type: ignore[return-value]

    def _new_id(self) -> int | None:
        assert self.world is not None
        tid = self.world.next_track_id()
        return tid if tid <= MAX_TRACK_ID else None

    def _add(self, agent: Agent, model: Model) -> None:
        assert self.world is not None
        self.world.agents.append(agent)
        self.world.models[agent.track_id] = model

    def _free(self, x: float, y: float, yaw: float, size: tuple[float, float, float], gap: float = 2.0) -> bool:
        """No body (ego included) overlaps this footprint grown by `gap` lengthwise."""
        assert self.world is not None
        bodies: list[Agent] = [self.world.ego, *self.world.agents]
        if not bodies:
            return True
        xy = np.array([(a.x, a.y) for a in bodies])
        yaws = np.array([a.yaw for a in bodies])
        sizes = np.array([EGO_SIZE if isinstance(a, Ego) else a.size for a in bodies])
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = xy[:, 0] - x, xy[:, 1] - y
        xr, yr = c * dx + s * dy, -s * dx + c * dy
        rel = yaws - yaw
        ext_x = np.abs(np.cos(rel)) * sizes[:, 0] / 2 + np.abs(np.sin(rel)) * sizes[:, 1] / 2
        ext_y = np.abs(np.sin(rel)) * sizes[:, 0] / 2 + np.abs(np.cos(rel)) * sizes[:, 1] / 2
        hit = (np.abs(xr) < size[0] / 2 + ext_x + gap) & (np.abs(yr) < size[1] / 2 + ext_y + 0.25)
        return not bool(hit.any())

    def _near_points(self, path: Path, lo: float, hi: float) -> np.ndarray:
        """Arc lengths on `path` whose distance to the region of interest is within [lo, hi]."""
        s = np.arange(2.0, path.length - 2.0, 2.0)
        if len(s) == 0:
            return s
        pts = path.points(2.0, 2.0 + 2.0 * (len(s) - 1), step=2.0)[: len(s)]
        d = np.min(np.hypot(pts[:, None, 0] - self.roi[None, :, 0], pts[:, None, 1] - self.roi[None, :, 1]), axis=1)
        return s[(d >= lo) & (d <= hi)]

    def _pick_route_s(self, inflow: bool, routes: list[Route] | None = None) -> tuple[Route, float] | None:
        routes = routes if routes is not None else list(self.map.routes)
        lo, hi = (INFLOW_MIN_M, INFLOW_MAX_M) if inflow else (0.0, PLACE_RANGE_M)
        options = []
        for r in routes:
            s = self._near_points(r.path, lo, hi)
            if inflow and len(s):
                assert self.world is not None
                ego = self.world.ego
                keep = []
                for si in s:  # traffic arriving: heading towards the ego, not leaving
                    x, y, h = r.path.at(float(si))
                    if math.cos(h) * (ego.x - x) + math.sin(h) * (ego.y - y) > 0:
                        keep.append(si)
                s = np.array(keep)
            if len(s):
                options.append((r, s))
        if not options:
            return None
        weights = np.array([len(s) for _, s in options], np.float64)
        r, s = options[int(self.rng.choice(len(options), p=weights / weights.sum()))]
        return r, float(s[int(self.rng.integers(len(s)))] + self.rng.uniform(-1.0, 1.0))

    # --- behaviours -----------------------------------------------------------------------------

    def _driver(self, label: str, inflow: bool, tow: bool = False) -> None:
        rng, opt = self.rng, self.options
        spec = CLASSES[label]
        cycle = label in ("bicycle", "scooter")
        tow = tow or (label == "truck" and "trailer" in self.classes and rng.random() < TOW_SHARE)
        routes = [r for r in self.map.routes if r.lane == self.map.roads[r.road].lanes - 1] if cycle else None
        if label == "bus":
            routes = [r for r in self.map.routes if r.turn == "straight"]
        pick = self._pick_route_s(inflow, routes)
        if pick is None:
            return
        route, s = pick
        road = self.map.roads[route.road]
        size = self._size(label, tractor=tow)
        d = -(road.lane_width / 2 - 0.55) if cycle else 0.0
        x, y, h = route.path.at(s, d)
        trailer_size = self._size("trailer") if tow else None
        if not self._free(x, y, h, size, gap=3.0):
            return
        if trailer_size is not None:
            back = size[0] / 2 - 1.2 + trailer_size[0] / 2
            tx, ty, th = route.path.at(s - back, d)
            if s - back < 1.0 or not self._free(tx, ty, th, trailer_size, gap=3.0):
                return
        tid = self._new_id()
        if tid is None:
            return
        v_des = float(rng.uniform(*spec.speed))
        start = opt.warmup_s
        waits = not inflow and rng.random() < 0.15
        kw: dict = dict(
            track_id=tid, label=label, size=size, route=route, s=s, d=d, v_des=v_des,
            v=0.0 if waits else v_des * float(rng.uniform(0.6, 1.0)),
            accel=float(rng.uniform(*{"truck": (0.7, 1.2), "bus": (0.8, 1.1), "motorcycle": (2.0, 3.0),
                                      "bicycle": (0.6, 1.0), "scooter": (0.6, 1.0)}.get(label, (1.2, 2.2)))),
            decel=float(rng.uniform(2.0, 3.0)), headway=float(rng.uniform(1.0, 1.8)),
            min_gap=float(rng.uniform(1.5, 2.5)),
        )
        if waits:
            kw["start_at"] = float(rng.uniform(0.0, start + 0.6 * opt.duration_s))
        if not cycle and not tow and rng.random() < 0.12:
            t, stops = float(rng.uniform(0.0, 5.0)), []
            while t < start + opt.duration_s:
                stops.append((t, float(rng.uniform(0.5, 3.0))))
                t += float(rng.uniform(5.0, 9.0))
            kw["stops"] = stops
        if route.change_to and not cycle and not tow and rng.random() < (0.5 if label == "motorcycle" else 0.3):
            kw["lane_changes"] = [float(rng.uniform(0.0, start + 0.8 * opt.duration_s))]
        if label == "bus" and rng.random() < 0.7:
            kw["bus_stop"] = (s + float(rng.uniform(20.0, 120.0)), float(rng.uniform(4.0, 10.0)))
        driver = Driver(**kw)
        self._add(driver, model_for(label, size, rng, ridden=True, tractor=tow))
        if trailer_size is not None:
            ttid = self._new_id()
            if ttid is None:
                return
            trailer = Towed(track_id=ttid, label="trailer", size=trailer_size, tractor=driver, hitch_m=-1.2)
            trailer.place()
            self._add(trailer, model_for("trailer", trailer_size, rng))

    def _parked_vehicle(self, label: str) -> None:
        size = self._size(label, ridden=False)
        need = max(1, math.ceil((size[0] + 0.6) / SLOT_LENGTH_M))
        run = self._free_slots(need)
        if run is None:
            return
        xs = np.mean([[s.x, s.y] for s in run], axis=0)
        yaw = run[0].yaw + (float(self.rng.uniform(-0.4, 0.4)) if label == "motorcycle" else
                            float(self.rng.normal(0.0, 0.03)))
        if self.rng.random() < 0.08:
            yaw += math.pi  # parked the other way round
        lateral = float(self.rng.uniform(-0.15, 0.15))
        x, y = float(xs[0]) - lateral * math.sin(yaw), float(xs[1]) + lateral * math.cos(yaw)
        if not self._free(x, y, yaw, size, gap=0.3):
            return
        tid = self._new_id()
        if tid is None:
            return
        for slot in run:
            self.used_slots.add(id(slot))
        self._add(Parked(tid, label, size, x, y, yaw), model_for(label, size, self.rng, ridden=False))

    def _free_slots(self, need: int) -> list[Slot] | None:
        slots = [s for s in self.map.slots if id(s) not in self.used_slots]
        if not slots:
            return None
        xy = np.array([(s.x, s.y) for s in slots])
        d = np.min(np.hypot(xy[:, None, 0] - self.roi[None, :, 0], xy[:, None, 1] - self.roi[None, :, 1]), axis=1)
        near = [slots[i] for i in np.flatnonzero(d < PLACE_RANGE_M)]
        if not near:
            return None
        for _ in range(8):
            first = near[int(self.rng.integers(len(near)))]
            run = [first]
            for k in range(1, need):
                nxt = next((s for s in near if s.road == first.road and s.side == first.side and
                            abs(s.s - (first.s + k * SLOT_LENGTH_M)) < 0.1), None)
                if nxt is None:
                    break
                run.append(nxt)
            if len(run) == need:
                return run
        return None

    def _reserve_ego_kerb(self, ego: Ego) -> None:
        """Keep the kerb free where the ego is parked or will park."""
        route = ego.route
        assert route is not None
        if ego.plan.kind == "drive":
            return
        if ego.plan.kind == "drive_then_park":
            s_lo, s_hi = ego.s + 0.2 * ego.v_des * ego.plan.switch_t, ego.s + ego.v_des * ego.plan.switch_t + 90.0
        else:
            s_lo, s_hi = ego.s - 10.0, ego.s + 10.0
        kerb = route.path.points(s_lo, min(s_hi, route.path.length), step=2.0, d=ego.kerb_d)
        for slot in self.map.slots:
            if (np.hypot(kerb[:, 0] - slot.x, kerb[:, 1] - slot.y) < 4.0).any():
                self.used_slots.add(id(slot))

    def _pavement_spot(self) -> tuple[Walkway, float] | None:
        pavements = [w for w in self.map.walkways if w.kind == "pavement"]
        options = [(w, self._near_points(w.path, 0.0, PLACE_RANGE_M)) for w in pavements]
        options = [(w, s) for w, s in options if len(s)]
        if not options:
            return None
        w, s = options[int(self.rng.integers(len(options)))]
        return w, float(s[int(self.rng.integers(len(s)))])

    def _standing(self) -> None:
        spot = self._pavement_spot()
        if spot is None:
            return
        w, s = spot
        width = self.map.roads[w.road].sidewalk_width
        x, y, _ = w.path.at(s, float(self.rng.uniform(-0.5, 0.5)) * (width - 0.8))
        size = self._size("pedestrian")
        yaw = float(self.rng.uniform(-math.pi, math.pi))
        tid = self._new_id()
        if tid is None or not self._free(x, y, yaw, size, gap=0.2):
            return
        self._add(Parked(tid, "pedestrian", size, x, y, yaw), model_for("pedestrian", size, self.rng))

    def _parked_cycle(self, label: str) -> None:
        spot = self._pavement_spot()
        if spot is None:
            return
        w, s = spot
        width = self.map.roads[w.road].sidewalk_width
        x, y, h = w.path.at(s, w.kerb * (width / 2 - 0.5))
        yaw = h + (math.pi / 2 if self.rng.random() < 0.6 else 0.0) + float(self.rng.normal(0.0, 0.15))
        size = self._size(label, ridden=False)
        tid = self._new_id()
        if tid is None or not self._free(x, y, yaw, size, gap=0.1):
            return
        self._add(Parked(tid, label, size, x, y, yaw), model_for(label, size, self.rng, ridden=False))

    def _walker(self, label: str, crossing: bool, inflow: bool) -> None:
        rng = self.rng
        spot = self._crossing_path() if crossing else None
        if spot is None:
            pavements = [w for w in self.map.walkways if w.kind == "pavement"]
            w = pavements[int(rng.integers(len(pavements)))]
            forward = rng.random() < 0.5
            path = w.path if forward else w.path.reversed()
            crossings = w.crossings if forward else tuple(
                Crossing(path.length - c.s1, path.length - c.s0, c.signal) for c in w.crossings)
            s_opts = self._near_points(path, *((INFLOW_MIN_M - 30, INFLOW_MAX_M - 30) if inflow else
                                               (0.0, PLACE_RANGE_M)))
            if len(s_opts) == 0:
                return
            s = float(s_opts[int(rng.integers(len(s_opts)))])
            width = self.map.roads[w.road].sidewalk_width
        else:
            path, crossings, s, width = spot
        spec = CLASSES[label]
        d = float(rng.uniform(-0.5, 0.5)) * (width - 0.8) if label == "pedestrian" else \
            float(rng.uniform(-0.2, 0.2)) * width
        size = self._size(label)
        x, y, h = path.at(s, d)
        tid = self._new_id()
        if tid is None or not self._free(x, y, h, size, gap=0.5):
            return
        v_des = float(rng.uniform(*spec.speed))
        pauses = [(s + float(rng.uniform(3.0, 25.0)), float(rng.uniform(2.0, 8.0)))] if rng.random() < 0.2 else []
        start_at = float(rng.uniform(0.0, self.options.warmup_s + 10.0)) if rng.random() < 0.1 else -math.inf
        walker = Walker(track_id=tid, label=label, size=size, path=path, s=s, d=d, v=v_des, v_des=v_des,
                        crossings=crossings, pauses=pauses, start_at=start_at)
        self._add(walker, model_for(label, size, rng))

    def _crossing_path(self) -> tuple[Path, tuple[Crossing, ...], float, float] | None:
        """Pavement, then across the road (at a crosswalk if there is one near, else anywhere), then on."""
        rng = self.rng
        roadmap = self.map
        if roadmap.layout == "intersection":
            return None  # pavement walkers there cross at the junction's signalled crosswalks
        road = roadmap.roads[0]
        s_axis = None
        for w in roadmap.walkways:
            mid = w.path.at(w.path.length / 2)
            if w.kind == "crosswalk" and np.hypot(self.roi[:, 0] - mid[0], self.roi[:, 1] - mid[1]).min() < PLACE_RANGE_M:
                s_axis = float(road.axis.project(np.array([mid[:2]]))[0][0])
        if s_axis is None or rng.random() < 0.3:  # no marked crosswalk near, or crossing where there is none
            near = self._near_points(road.axis, 0.0, PLACE_RANGE_M * 0.7)
            if len(near) == 0:
                return None
            s_axis = float(near[int(rng.integers(len(near)))])
        side = 1 if rng.random() < 0.5 else -1
        pave = road.half_width + road.sidewalk_width / 2
        lead = float(rng.uniform(3.0, 25.0))
        tail = float(rng.uniform(5.0, 30.0))
        along = 1 if rng.random() < 0.5 else -1
        a = road.axis.points(s_axis - along * lead, s_axis, d=side * pave)
        b = road.axis.points(s_axis, s_axis + along * tail, d=-side * pave)
        x0, y0, h = road.axis.at(s_axis, side * pave)
        x1, y1, _ = road.axis.at(s_axis, -side * pave)
        across = np.linspace((x0, y0), (x1, y1), max(int(2 * pave / 0.5), 2) + 1)
        path = join(a, across[1:-1], b)
        s_kerb0 = lead + road.sidewalk_width / 2
        s_kerb1 = lead + 2 * pave - road.sidewalk_width / 2
        return path, (Crossing(s_kerb0, s_kerb1, None),), float(rng.uniform(0.0, lead - 1.0)), road.sidewalk_width
