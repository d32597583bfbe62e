"""When may the vehicle train? A rule over the CAN-derived vehicle state, with a hold time.

Parked = gear in P (if required), standing still, ignition as required, and power available
(charging, or the battery above a state of charge). A step starts only after the rule has held for
`hold_s`, and is preempted as soon as it stops holding: the vehicle is about to drive.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..config import DaemonConfig
from ..record.vehicle_state import VehicleState


@dataclass(frozen=True)
class Verdict:
    parked: bool  # the rule holds now
    ready: bool  # ... and has held for hold_s
    why_not: tuple[str, ...]  # what fails, for status


class ParkedRule:
    def __init__(self, cfg: DaemonConfig) -> None:
        self.cfg = cfg
        self._since_ns: int | None = None

    def check(self, s: VehicleState | None) -> tuple[str, ...]:
        c = self.cfg
        if s is None or s.t_ns == 0:
            return ("no vehicle state yet",)
        fails = []
        if c.require_park_gear and s.gear != "P":
            fails.append(f"gear {s.gear or 'unknown'}")
        if s.speed_mps is None or abs(s.speed_mps) > c.max_speed_mps:
            fails.append(f"speed {s.speed_mps if s.speed_mps is not None else 'unknown'}")
        if c.require_ignition_off and s.ignition is not False:
            fails.append("ignition on")
        charging = s.charging is True
        soc_ok = s.soc is not None and s.soc >= c.min_soc
        if c.power == "charging" and not charging:
            fails.append("not charging")
        elif c.power == "charging_or_soc" and not (charging or soc_ok):
            fails.append(f"not charging and battery {s.soc if s.soc is not None else 'unknown'} < {c.min_soc}")
        return tuple(fails)

    def evaluate(self, s: VehicleState | None, now_ns: int) -> Verdict:
        fails = self.check(s)
        if fails:
            self._since_ns = None
            return Verdict(False, False, fails)
        if self._since_ns is None:
            self._since_ns = now_ns
        held = (now_ns - self._since_ns) / 1e9
        if held < self.cfg.hold_s:
            return Verdict(True, False, (f"parked for {held:.0f} of {self.cfg.hold_s:.0f} s",))
        return Verdict(True, True, ())
