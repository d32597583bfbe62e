"""Motion models of the simulated agents.

- `Parked`: never moves (parked vehicles, parked cycles, standing pedestrians).
- `Driver`: follows a route by arc length with the Intelligent Driver Model (IDM, Treiber 2000), so it
  slows behind whatever is ahead in its lane, stops at red lights, slows for bends, and can change lane,
  brake to a stop and go again (stop-and-go), wait for a while and then pull away, or stop at a bus stop.
- `Walker`: walks along a walkway; waits at the kerb for its green or a gap in traffic, pauses, crosses.
- `Towed`: a trailer behind its tractor, on the tractor's route.

Every model reduces motion to (s, d) on a path; the world turns that into a pose and finite-difference
velocity, so velocities are exactly the motion over ground between steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .paths import Path
from .roads import Crossing, Route, SignalPlan

IDM_DELTA = 4.0  # free-road exponent
MAX_BRAKE = 8.0  # m/s², emergency limit
LATERAL_ACCEL = 2.2  # m/s², comfortable in bends: v ≤ sqrt(a / |curvature|)
MIN_BEND_SPEED = 2.5  # m/s
AMBER_COMMIT_S = 1.2  # closer to the stop line than this at amber: drive on
PED_ACCEL = 0.9  # m/s²
PED_DECEL = 2.0  # m/s²
KERB_WAIT_M = 0.4  # a waiting pedestrian stands this far before the carriageway
GAP_ACCEPT_S = 5.0  # a pedestrian crosses unsignalised when no vehicle is closer in time than this
# A walker at the end of its pavement lingers this long, then leaves (a doorway, a bus): longer than a
# generated sequence (23 s), so none vanishes from one; without it a parked ego beside the pavement's
# end gathered 90 people standing on one spot in 10 minutes.
WALKER_LINGER_S = 30.0
NO_GAP = math.inf
PULL_OUT_M = 12.0  # road length over which a vehicle leaves the kerb
MIN_LATERAL_M = 15.0  # the shortest lane change


@dataclass
class Obstacle:
    """What is ahead of a driver in its lane (from the world's corridor search): gap and speed."""

    gap: float = NO_GAP  # bumper to bumper, metres
    speed: float = 0.0


@dataclass
class StepContext:
    t: float
    signal: SignalPlan | None
    ahead: dict[int, Obstacle]  # track id -> nearest obstacle in its corridor
    lane_free: object  # callable(agent, d_target) -> bool
    gap_free: object  # callable(x, y, seconds) -> bool: no vehicle reaches (x, y) within that time


@dataclass
class Agent:
    track_id: int
    label: str
    size: tuple[float, float, float]  # length, width, height
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    speed: float = 0.0
    vx: float = 0.0  # over ground, map frame
    vy: float = 0.0
    alive: bool = True
    drives: bool = False  # takes part in the corridor search as a follower

    def step(self, dt: float, ctx: StepContext) -> None:
        """Advance by dt seconds."""

    def _moved(self, x: float, y: float, yaw: float, dt: float) -> None:
        self.vx, self.vy = (x - self.x) / dt, (y - self.y) / dt
        self.speed = math.hypot(self.vx, self.vy)
        self.x, self.y, self.yaw = x, y, yaw


@dataclass
class Parked(Agent):
    pass


def idm_accel(v: float, v_des: float, gap: float, v_lead: float, a: float, b: float, headway: float,
              min_gap: float) -> float:
    """IDM acceleration; an infinite gap means free road."""
    v_des = max(v_des, 0.1)
    free = 1.0 - (v / v_des) ** IDM_DELTA
    if gap == NO_GAP:
        return a * free
    s_star = min_gap + max(0.0, v * headway + v * (v - v_lead) / (2.0 * math.sqrt(a * b)))
    return max(a * (free - (s_star / max(gap, 0.05)) ** 2), -MAX_BRAKE)


@dataclass
class LateralMove:
    """A smooth move of the lateral offset from d0 to d1 over a stretch of road (lane change, pulling
    out or over). Tied to distance, not time, so the heading it adds (atan of the slope) stays that of a
    real vehicle whatever its speed."""

    s0: float
    length: float
    d0: float
    d1: float

    def offset(self, s: float) -> float:
        u = min(max((s - self.s0) / self.length, 0.0), 1.0)
        return self.d0 + (self.d1 - self.d0) * (1.0 - math.cos(math.pi * u)) / 2.0

    def slope(self, s: float) -> float:
        """d(offset)/ds."""
        u = (s - self.s0) / self.length
        if not 0.0 < u < 1.0:
            return 0.0
        return (self.d1 - self.d0) * math.pi * math.sin(math.pi * u) / (2.0 * self.length)

    def done(self, s: float) -> bool:
        return s >= self.s0 + self.length


@dataclass
class Driver(Agent):
    route: Route | None = None
    s: float = 0.0
    d: float = 0.0  # lateral offset from the route (left positive)
    v: float = 0.0  # speed along the route
    v_des: float = 10.0
    accel: float = 1.5  # IDM a
    decel: float = 2.5  # IDM b
    headway: float = 1.4  # s
    min_gap: float = 2.0  # m
    start_at: float = -math.inf  # hold still until then (waiting, then pulling away)
    pull_out: bool = False  # at start_at, move from the kerb (the current d) into the lane
    lane_changes: list[float] = field(default_factory=list)  # times at which to try a lane change
    lane_change_s: float = 4.0  # duration of one
    stops: list[tuple[float, float]] = field(default_factory=list)  # (time, hold seconds): stop-and-go
    bus_stop: tuple[float, float] | None = None  # (arc length, hold seconds)
    obeys_signal: bool = True
    drives: bool = True
    kappa: float = 0.0  # curvature of the route just ahead (the world's corridor search bends by it)
    move: LateralMove | None = None
    _stop_target: float | None = None  # arc length of a planned stop in progress
    _hold_s: float = 0.0  # how long to stand at that stop
    _hold_until: float = -math.inf

    def __post_init__(self) -> None:
        self.place()

    def place(self) -> None:
        assert self.route is not None
        self.x, self.y, self.yaw = self.route.path.at(self.s, self.d)
        self.vx, self.vy = self.v * math.cos(self.yaw), self.v * math.sin(self.yaw)
        self.speed = self.v

    def step(self, dt: float, ctx: StepContext) -> None:
        route = self.route
        assert route is not None
        t = ctx.t
        half = self.size[0] / 2
        if t < self.start_at or t < self._hold_until:
            self._moved(self.x, self.y, self.yaw, dt)
            return
        if self.pull_out:
            self.pull_out = False
            self.move = LateralMove(self.s, PULL_OUT_M, self.d, 0.0)
        ahead = ctx.ahead.get(self.track_id, Obstacle())
        gap, v_lead = ahead.gap, ahead.speed
        stop_gap = self._planned_stop_gap(t, half)
        if stop_gap is not None and stop_gap < gap:
            gap, v_lead = stop_gap, 0.0
        signal_gap = self._signal_gap(ctx, half)
        if signal_gap is not None and signal_gap < gap:
            gap, v_lead = signal_gap, 0.0
        kappa = self.kappa = route.path.curvature_ahead(self.s)
        v_des = self.v_des if abs(kappa) < 1e-4 else min(self.v_des, max(MIN_BEND_SPEED,
                                                                            math.sqrt(LATERAL_ACCEL / abs(kappa))))
        a = idm_accel(self.v, v_des, gap, v_lead, self.accel, self.decel, self.headway, self.min_gap)
        v_new = max(self.v + a * dt, 0.0)
        self.s += (self.v + v_new) / 2.0 * dt
        self.v = v_new
        if self._stop_reached(half):
            self._hold_until = t + self._hold_s
            self._stop_target = None
        self._lateral(t, ctx)
        if self.s >= route.path.length - 1.0:
            self.alive = False
            return
        x, y, h = route.path.at(self.s, self.d)
        if self.move is not None:
            h += math.atan(self.move.slope(self.s))
        self._moved(x, y, h, dt)

    def _planned_stop_gap(self, t: float, half: float) -> float | None:
        """Gap to a planned stop (stop-and-go, bus stop): a virtual stopped car at the stop point."""
        if self._stop_target is None:
            if self.stops and t >= self.stops[0][0]:
                _, self._hold_s = self.stops.pop(0)
                self._stop_target = self.s + self.stop_distance() + half
            elif self.bus_stop is not None and self.bus_stop[0] - self.s < 60.0:
                self._stop_target, self._hold_s = self.bus_stop[0] + half, self.bus_stop[1]
                self.bus_stop = None
        if self._stop_target is None:
            return None
        return max(self._stop_target - self.s - half, 0.0)

    def _stop_reached(self, half: float) -> bool:
        """Standing at a planned stop: its hold begins. (Until 1.1 this forgot the half length and a
        planned stop never ended: stop-and-go vehicles and buses at their stop stood for good.)"""
        return self._stop_target is not None and self.v < 0.05 and \
            self._stop_target - self.s - half < self.min_gap + 1.0

    def stop_distance(self) -> float:
        """How far ahead a planned stop is put when it begins: a comfortable braking distance."""
        return self.v * self.v / (2.0 * self.decel) + 1.0

    def _signal_gap(self, ctx: StepContext, half: float) -> float | None:
        route = self.route
        assert route is not None
        if not self.obeys_signal or ctx.signal is None or route.stop_s is None or route.signal is None:
            return None
        to_line = route.stop_s - (self.s + half)
        if to_line < -0.5 or to_line > 80.0:
            return None
        phase = ctx.signal.phase(route.signal, ctx.t)
        if phase == "green":
            return None
        if phase == "amber" and (to_line < self.v * AMBER_COMMIT_S or to_line < self.v ** 2 / (2 * MAX_BRAKE / 2)):
            return None
        return max(to_line, 0.0)

    def _lateral(self, t: float, ctx: StepContext) -> None:
        route = self.route
        assert route is not None
        if self.move is not None:
            self.d = self.move.offset(self.s)
            if self.move.done(self.s):
                self.move = None
            return
        if not self.lane_changes or t < self.lane_changes[0] or self.v < 3.0:
            return
        in_window = any(a <= self.s <= b - self.v * self.lane_change_s for a, b in route.change_windows)
        targets = [self.d + dd for dd in route.change_to if abs(self.d + dd) < abs(dd) + 0.5]
        if not in_window or not targets:
            self.lane_changes[0] = t + 1.0
            return
        target = targets[0]
        if not ctx.lane_free(self, target):  # type: ignore[operator]
            self.lane_changes[0] = t + 1.0
            return
        self.lane_changes.pop(0)
        self.move = LateralMove(self.s, max(self.v * self.lane_change_s, MIN_LATERAL_M), self.d, target)


@dataclass
class Towed(Agent):
    """A trailer: on its tractor's route, a hitch length behind it."""

    tractor: Driver | None = None
    hitch_m: float = 1.0

    def place(self) -> None:
        self._follow(None)

    def step(self, dt: float, ctx: StepContext) -> None:
        self._follow(dt)

    def _follow(self, dt: float | None) -> None:
        tr = self.tractor
        assert tr is not None and tr.route is not None
        s = tr.s - (tr.size[0] / 2 + self.hitch_m + self.size[0] / 2)
        x, y, h = tr.route.path.at(s, tr.d)
        if dt is None:
            self.x, self.y, self.yaw = x, y, h
            self.vx, self.vy, self.speed = tr.v * math.cos(h), tr.v * math.sin(h), tr.v
        else:
            self._moved(x, y, h, dt)
        if not tr.alive:
            self.alive = False


@dataclass
class Walker(Agent):
    path: Path | None = None
    s: float = 0.0
    d: float = 0.0  # offset within the pavement
    v: float = 0.0
    v_des: float = 1.3
    crossings: tuple[Crossing, ...] = ()
    pauses: list[tuple[float, float]] = field(default_factory=list)  # (arc length, seconds) to stand still
    start_at: float = -math.inf
    _hold_until: float = -math.inf
    _arrived_at: float = math.inf

    def __post_init__(self) -> None:
        assert self.path is not None
        self.x, self.y, self.yaw = self.path.at(self.s, self.d)
        self.vx, self.vy = self.v * math.cos(self.yaw), self.v * math.sin(self.yaw)
        self.speed = self.v

    def step(self, dt: float, ctx: StepContext) -> None:
        path = self.path
        assert path is not None
        t = ctx.t
        target = self.v_des
        stop_at = None
        if t < self.start_at or t < self._hold_until:
            target, self.v = 0.0, 0.0
        if self.pauses and self.s >= self.pauses[0][0]:
            self._hold_until = t + self.pauses.pop(0)[1]
            target, self.v = 0.0, 0.0
        for c in self.crossings:
            if self.s < c.s0 and c.s0 - self.s < 4.0 and not self._may_cross(c, ctx):
                stop_at = max(c.s0 - KERB_WAIT_M, self.s)
                break
        if stop_at is not None:
            room = stop_at - self.s
            target = min(target, math.sqrt(max(2.0 * PED_DECEL * max(room, 0.0), 0.0)))
        if target > self.v:
            self.v = min(target, self.v + PED_ACCEL * dt)
        else:
            self.v = max(target, self.v - PED_DECEL * dt)
        self.s = min(self.s + self.v * dt, path.length)
        if stop_at is not None:
            self.s = min(self.s, stop_at)
        if self.s >= path.length:
            self.v = 0.0
            self._arrived_at = min(self._arrived_at, t)
            if t - self._arrived_at > WALKER_LINGER_S:
                self.alive = False
                return
        x, y, h = path.at(self.s, self.d)
        if self.v < 0.05:
            h = self.yaw  # standing: keep facing where it faced
        self._moved(x, y, h, dt)

    def _may_cross(self, c: Crossing, ctx: StepContext) -> bool:
        if c.signal is not None and ctx.signal is not None:
            return ctx.signal.phase(c.signal, ctx.t) == "green"
        assert self.path is not None
        x, y, _ = self.path.at((c.s0 + c.s1) / 2)
        return bool(ctx.gap_free(x, y, GAP_ACCEPT_S))  # type: ignore[operator]
