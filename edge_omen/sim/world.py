"""The steppable world: `world.step(dt)` advances time, `world.state()` is a snapshot to render or log.

Nothing here reads a clock, so a generator can step it as fast as it likes and a live source can step
it by the wall time elapsed. Followers see what is ahead of them through one vectorised corridor search
per step (each driver's lane ahead, bent by the curvature of its route), so queues, yielding to
crossing pedestrians and slowing behind slower traffic all come out of the same IDM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .agents import Agent, Driver, Obstacle, StepContext
from .ego import EGO_SIZE, Ego, EgoState
from .look import Look
from .roads import RoadMap, SignalPlan
from .shapes import Model

CORRIDOR_MARGIN_M = 0.35  # lateral clearance a driver wants
LOOKAHEAD_M = 70.0
LANE_FREE_AHEAD_M = 14.0
LANE_FREE_BEHIND_M = 10.0
DESPAWN_M = 200.0
INFLOW_PERIOD_S = 1.0


@dataclass(frozen=True)
class Prop:
    """Static scenery: buildings, trees, lamps, signals. Never labelled (mask id 0)."""

    x: float
    y: float
    yaw: float
    model: Model
    kind: str  # building, lamp, tree, signal


@dataclass(frozen=True)
class Scene:
    """The parts of a world that do not change: map, look, scenery, and the region the ego will see."""

    roadmap: RoadMap
    look: Look
    props: tuple[Prop, ...]
    bounds: tuple[float, float, float, float]  # x0, y0, x1, y1 of the region worth drawing (map frame)
    ego_model: Model


@dataclass(frozen=True)
class ObjectState:
    track_id: int
    label: str
    x: float
    y: float
    yaw: float
    size: tuple[float, float, float]
    vx: float  # over ground, map frame
    vy: float
    model: Model


@dataclass(frozen=True)
class WorldState:
    t: float
    ego: EgoState
    objects: tuple[ObjectState, ...]
    signal: tuple[str, str] | None  # phase of each signal group


class World:
    def __init__(self, scene: Scene, ego: Ego, agents: list[Agent], models: dict[int, Model],
                 spawn: Callable[[World], None] | None = None, t: float = 0.0) -> None:
        self.scene = scene
        self.ego = ego
        self.agents = agents
        self.models = models
        self.t = t
        self._spawn = spawn
        self._next_inflow = t + INFLOW_PERIOD_S
        self._retired = 0  # highest track id already removed

    @property
    def signal_plan(self) -> SignalPlan | None:
        return self.scene.roadmap.signal

    def step(self, dt: float, traffic: bool = True) -> None:
        """Advance by `dt`. With `traffic` False only the ego moves and nothing spawns: the live vehicle's
        cameras are off in park, so the traffic around it is not seen, and a day parked beside a busy
        junction gathers agents that would cost more CPU every hour (44 to 101 in 250 s in world 1.0)."""
        if not dt > 0:
            raise ValueError(f"world.step needs dt > 0, got {dt}")
        movers: list[Agent] = [self.ego, *self.agents] if traffic else [self.ego]
        bodies = _Bodies(movers)
        ahead = bodies.corridors()
        ctx = StepContext(self.t, self.signal_plan, ahead, bodies.lane_free, bodies.gap_free)
        for a in movers:
            a.step(dt, ctx)
        self.t += dt
        if not traffic:
            self._next_inflow += dt  # the inflow resumes in its rhythm, not in a burst
            return
        ex, ey = self.ego.x, self.ego.y
        kept = [a for a in self.agents if a.alive and math.hypot(a.x - ex, a.y - ey) < DESPAWN_M]
        if len(kept) != len(self.agents):
            gone = {a.track_id for a in self.agents} - {a.track_id for a in kept}
            for tid in gone:
                self._retired = max(self._retired, tid)
                del self.models[tid]
            self.agents = kept
        if self._spawn is not None and self.t >= self._next_inflow:
            self._next_inflow += INFLOW_PERIOD_S
            self._spawn(self)

    def state(self) -> WorldState:
        plan = self.signal_plan
        return WorldState(
            t=self.t,
            ego=self.ego.snapshot(self.t),
            objects=tuple(ObjectState(a.track_id, a.label, a.x, a.y, a.yaw, a.size, a.vx, a.vy,
                                      self.models[a.track_id]) for a in self.agents),
            signal=None if plan is None else (plan.phase(0, self.t), plan.phase(1, self.t)),
        )

    def next_track_id(self) -> int:
        """A track id never used before in this world (ids are never reused)."""
        return max([self._retired, *self.models]) + 1


class _Bodies:
    """Every moving or parked body as arrays, for one step's corridor, lane and gap queries."""

    def __init__(self, agents: list[Agent]) -> None:
        self.agents = agents
        n = len(agents)
        self.ids = np.array([a.track_id for a in agents], np.int64)
        self.xy = np.array([(a.x, a.y) for a in agents], np.float64).reshape(n, 2)
        self.yaw = np.array([a.yaw for a in agents], np.float64)
        size = np.array([EGO_SIZE if isinstance(a, Ego) else a.size for a in agents], np.float64).reshape(n, 3)
        self.hl, self.hw = size[:, 0] / 2, size[:, 1] / 2
        self.speed = np.array([a.speed for a in agents], np.float64)
        self.drives = np.array([a.drives for a in agents], bool)

    def corridors(self) -> dict[int, Obstacle]:
        d = np.flatnonzero(self.drives)
        if len(d) == 0:
            return {}
        kappa = np.array([getattr(self.agents[i], "kappa", 0.0) for i in d])
        c, s = np.cos(self.yaw[d])[:, None], np.sin(self.yaw[d])[:, None]
        dx = self.xy[None, :, 0] - self.xy[d, None, 0]  # (M, N)
        dy = self.xy[None, :, 1] - self.xy[d, None, 1]
        xr, yr = c * dx + s * dy, -s * dx + c * dy
        rel = self.yaw[None, :] - self.yaw[d, None]
        cr, sr = np.abs(np.cos(rel)), np.abs(np.sin(rel))
        ext_x = cr * self.hl[None] + sr * self.hw[None]
        ext_y = sr * self.hl[None] + cr * self.hw[None]
        bend = yr - kappa[:, None] * xr * xr / 2.0
        gap = xr - self.hl[d, None] - ext_x
        # the margin is kept from traffic; a parked body or a pedestrian is passed as long as it is not in
        # the way itself: a parked trailer 1 cm into the margin used to hold a queue behind it for good
        lateral, touching = np.abs(bend), self.hw[d, None] + ext_y
        margin = np.where(self.drives, CORRIDOR_MARGIN_M, 0.0)[None, :]
        inside = (xr > 0) & (lateral < touching + margin) & (gap < LOOKAHEAD_M)
        # nor is a body waited for that is already beside the driver and only grazes the margin
        inside &= ~((gap < 0) & (lateral >= touching))
        inside[np.arange(len(d)), d] = False
        gap = np.where(inside, gap, np.inf)
        j = gap.argmin(axis=1)
        rows = np.arange(len(d))
        best = gap[rows, j]
        leader = {int(self.ids[d[r]]): int(self.ids[j[r]]) for r in rows if np.isfinite(best[r])}
        out: dict[int, Obstacle] = {}
        for r in rows:
            me = int(self.ids[d[r]])
            if not np.isfinite(best[r]):
                continue
            other = leader[me]
            if leader.get(other) == me and me > other:
                continue  # two drivers waiting for each other: the lower id goes first
            v_lead = max(float(self.speed[j[r]] * math.cos(rel[r, j[r]])), 0.0)
            out[me] = Obstacle(max(float(best[r]), 0.0), v_lead)
        return out

    def lane_free(self, agent: Agent, d_target: float) -> bool:
        """No body beside or just ahead/behind the agent in the lane at lateral offset d_target."""
        assert isinstance(agent, Driver)
        c, s = math.cos(agent.yaw), math.sin(agent.yaw)
        dx, dy = self.xy[:, 0] - agent.x, self.xy[:, 1] - agent.y
        xr, yr = c * dx + s * dy, -s * dx + c * dy
        shift = d_target - agent.d
        near = (xr > -LANE_FREE_BEHIND_M - agent.v) & (xr < LANE_FREE_AHEAD_M + agent.v) & \
               (np.abs(yr - shift) < agent.size[1] / 2 + self.hw + CORRIDOR_MARGIN_M)
        near &= self.ids != agent.track_id
        return not bool(near.any())

    def gap_free(self, x: float, y: float, seconds: float) -> bool:
        """No driving body would reach (x, y) within `seconds` (or is already within 6 m of it)."""
        dx, dy = x - self.xy[:, 0], y - self.xy[:, 1]
        dist = np.hypot(dx, dy)
        towards = np.cos(self.yaw) * dx + np.sin(self.yaw) * dy > 0
        coming = self.drives & towards & ((dist < 6.0) | (dist < self.speed * seconds + 6.0))
        return not bool(coming.any())


