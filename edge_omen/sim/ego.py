"""The ego vehicle: it drives a route like any other driver, and it can be parked, pull out or pull over.

Its state carries what the vehicle's CAN bus reports (gear, ignition, steering, battery, charging), so
the recorder and the daemon can see a parked, charging car in the same bytes a real one sends.
base_link is the centre of the rear axle on the ground; the box centre is `CENTRE_AHEAD_M` ahead of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from .agents import PULL_OUT_M, Driver, LateralMove, StepContext

EGO_SIZE = (4.8, 1.9, 1.6)  # length, width, height (m)
WHEELBASE_M = 2.85
TRACK_M = 1.62
CENTRE_AHEAD_M = 1.35  # from the rear axle to the box centre
STEERING_RATIO = 15.5
BATTERY_KWH = 75.0
CHARGE_KW = 11.0  # AC wallbox
MASS_KG = 1900.0
DRAG_N_PER_V2 = 0.5 * 1.2 * 0.62  # ½ ρ Cd·A
ROLLING_N = 0.011 * MASS_KG * 9.81
AUX_KW = 0.4
DRIVE_EFFICIENCY = 0.88
REGEN_SHARE = 0.6
PULL_S = 4.0  # duration of pulling into the kerb at speed
PULL_OVER_MIN_M = 15.0
IGNITION_START_S = 0.6  # cranking phase before ON

PlanKind = Literal["drive", "parked", "park_then_drive", "drive_then_park"]
PLAN_KINDS: tuple[PlanKind, ...] = ("drive", "parked", "park_then_drive", "drive_then_park")
PLAN_SHARE = (0.7, 0.1, 0.1, 0.1)
Gear = Literal["P", "R", "N", "D"]
Ignition = Literal["OFF", "ACC", "ON", "START"]


@dataclass(frozen=True)
class EgoPlan:
    kind: PlanKind
    switch_t: float = math.inf  # when parking ends (park_then_drive) or begins (drive_then_park)
    charging: bool = False  # plugged in while parked
    soc: float = 60.0  # state of charge at the start (%)


@dataclass(frozen=True)
class EgoState:
    """The ego at one instant: pose of base_link in the map and what its ECUs know."""

    t: float
    x: float
    y: float
    yaw: float
    speed: float  # m/s, signed along the heading
    accel: float  # m/s²
    yaw_rate: float  # rad/s
    curvature: float  # 1/m
    gear: Gear
    ignition: Ignition
    soc: float  # %
    battery_v: float
    battery_a: float  # positive discharging
    charging: bool
    brake: bool

    @property
    def road_wheel_angle(self) -> float:
        return math.atan(WHEELBASE_M * self.curvature)

    @property
    def steering_wheel_deg(self) -> float:
        return math.degrees(self.road_wheel_angle) * STEERING_RATIO

    def wheel_speeds(self) -> tuple[float, float, float, float]:
        """Front left, front right, rear left, rear right wheel speeds (m/s) from speed and curvature."""
        v, k = abs(self.speed), self.curvature
        rl, rr = v * (1 - k * TRACK_M / 2), v * (1 + k * TRACK_M / 2)
        fl = math.hypot(rl, v * k * WHEELBASE_M)
        fr = math.hypot(rr, v * k * WHEELBASE_M)
        return (max(fl, 0.0), max(fr, 0.0), max(rl, 0.0), max(rr, 0.0))


@dataclass
class Ego(Driver):
    """A driver with a plan; its `route` position is the box centre like every other agent's."""

    plan: EgoPlan = field(default_factory=lambda: EgoPlan("drive"))
    kerb_d: float = -3.0
    gear: Gear = "D"
    ignition: Ignition = "ON"
    soc: float = 60.0
    charging: bool = False
    accel_now: float = 0.0
    yaw_rate: float = 0.0
    curvature: float = 0.0
    battery_a: float = 0.0
    _parked_since: float | None = None

    def __post_init__(self) -> None:
        self.soc = self.plan.soc
        if self.plan.kind in ("parked", "park_then_drive"):
            self.d, self.v = self.kerb_d, 0.0
            self.gear, self.ignition = "P", "OFF"
            self.charging = self.plan.charging
            self.start_at = self.plan.switch_t if self.plan.kind == "park_then_drive" else math.inf
            self._parked_since = -math.inf
        if self.plan.kind == "drive_then_park":
            self.stops = [(self.plan.switch_t, math.inf)]
        super().__post_init__()

    def _stop_reached(self, half: float) -> bool:
        return False  # the ego's one planned stop is parking, which it ends by its own plan below

    def step(self, dt: float, ctx: StepContext) -> None:
        t = ctx.t
        yaw0, v0 = self.yaw, self.v
        plan = self.plan
        if plan.kind == "park_then_drive":
            if t >= plan.switch_t - 3.0:
                self.charging = False
            if plan.switch_t - 2.0 <= t < plan.switch_t - 2.0 + IGNITION_START_S:
                self.ignition = "START"
            elif t >= plan.switch_t - 2.0 + IGNITION_START_S:
                self.ignition = "ON"
            if t >= plan.switch_t and self.gear == "P":
                self.gear = "D"
                self.move = LateralMove(self.s, PULL_OUT_M, self.d, 0.0)
                self._parked_since = None
        if plan.kind == "drive_then_park" and t >= plan.switch_t and self.move is None and self._parked_since is None:
            if abs(self.d - self.kerb_d) > 0.05:
                self.move = LateralMove(self.s, self._pull_over_m(), self.d, self.kerb_d)
        super().step(dt, ctx)
        if self.move is not None and self.v < 0.01 and self.move.done(self.s):
            self.d, self.move = self.move.d1, None  # stopped (holding) just as the pull-over ended
        if plan.kind == "drive_then_park" and t >= plan.switch_t and self.v < 0.01 and self.move is None:
            if self._parked_since is None:
                self._parked_since = t
            self.gear = "P"
            if t - self._parked_since > 2.0:
                self.ignition = "OFF"
            if t - self._parked_since > 5.0:
                self.charging = plan.charging
        self.accel_now = (self.v - v0) / dt
        self.yaw_rate = _wrap(self.yaw - yaw0) / dt
        if self.v > 0.3:
            self.curvature = self.yaw_rate / self.v
        self._battery(dt)

    def _pull_over_m(self) -> float:
        return max(self.v * PULL_S, PULL_OVER_MIN_M)

    def stop_distance(self) -> float:
        """Pulling over: stand still only once at the kerb."""
        return max(super().stop_distance(), self._pull_over_m() + 2.0)

    def _battery(self, dt: float) -> None:
        v = self.v
        wheel_w = v * (MASS_KG * self.accel_now + DRAG_N_PER_V2 * v * v + (ROLLING_N if v > 0.01 else 0.0))
        if wheel_w >= 0:
            power_kw = wheel_w / DRIVE_EFFICIENCY / 1000.0
        else:
            power_kw = wheel_w * REGEN_SHARE / 1000.0
        if self.ignition in ("ON", "START"):
            power_kw += AUX_KW
        if self.charging:
            power_kw -= CHARGE_KW
        self.soc = min(max(self.soc - power_kw * dt / 3600.0 / BATTERY_KWH * 100.0, 0.0), 100.0)
        self.battery_a = power_kw * 1000.0 / self.battery_v

    @property
    def battery_v(self) -> float:
        return 330.0 + 0.9 * self.soc - 0.05 * self.battery_a

    def snapshot(self, t: float) -> EgoState:
        """The state at time t (base_link pose: the rear axle, `CENTRE_AHEAD_M` behind the box centre)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return EgoState(t=t, x=self.x - CENTRE_AHEAD_M * c, y=self.y - CENTRE_AHEAD_M * s, yaw=self.yaw,
                        speed=self.v, accel=self.accel_now, yaw_rate=self.yaw_rate,
                        curvature=self.curvature if self.v > 0.3 else 0.0, gear=self.gear,
                        ignition=self.ignition, soc=self.soc, battery_v=self.battery_v,
                        battery_a=self.battery_a, charging=self.charging, brake=self.accel_now < -0.3 or
                        self.gear == "P" or self.v < 0.01)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
