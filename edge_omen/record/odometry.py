"""Ego pose by dead reckoning from CAN wheel speed and yaw rate, for vehicles without GNSS.

Midpoint integration of a unicycle model in a `map` frame anchored where recording started. It drifts
(as any odometry does) but is smooth and exact over the seconds a forecast spans, which is what the
future-trajectory labels need.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from ..sequence.records import Pose
from .samples import PoseSample
from .vehicle_state import VehicleState

EMIT_PERIOD_NS = 50_000_000  # 20 Hz of pose is plenty between 2 Hz keyframes
MAX_STEP_NS = 1_000_000_000  # a longer silence is a gap: do not integrate across it


class OdometryPose:
    def __init__(self, sink: Callable[[PoseSample], object]) -> None:
        self.sink = sink
        self.x = self.y = self.yaw = 0.0
        self._last_ns: int | None = None
        self._last_emit_ns: int | None = None

    def feed(self, s: VehicleState) -> PoseSample | None:
        if s.speed_mps is None or s.yaw_rate_rps is None:
            return None
        if self._last_ns is not None:
            dt_ns = s.t_ns - self._last_ns
            if dt_ns <= 0:
                return None
            if dt_ns <= MAX_STEP_NS:
                dt = dt_ns / 1e9
                mid = self.yaw + s.yaw_rate_rps * dt / 2
                self.x += s.speed_mps * math.cos(mid) * dt
                self.y += s.speed_mps * math.sin(mid) * dt
                self.yaw += s.yaw_rate_rps * dt
        self._last_ns = s.t_ns
        if self._last_emit_ns is not None and s.t_ns - self._last_emit_ns < EMIT_PERIOD_NS:
            return None
        self._last_emit_ns = s.t_ns
        sample = PoseSample(s.t_ns, Pose.from_xy_yaw(self.x, self.y, self.yaw), "odometry")
        self.sink(sample)
        return sample
