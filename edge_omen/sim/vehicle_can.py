"""The simulated vehicle's CAN bus: the ego state encoded with the shipped DBC (`vehicle.dbc`).

Each message has its own period and phase, like real ECUs; frames carry a rolling counter and a
checksum (0xFF minus the byte sum of bytes 0..6 and the frame id), except WHEEL_SPEEDS, which uses all
8 bytes for four 16-bit speeds. Signal names and units follow the [can] *_signal defaults of the
configuration (VehicleSpeed m/s, YawRate rad/s, SteeringAngle rad, Gear P/R/N/D, Ignition, Charging,
StateOfCharge %), so the recorder decodes this vehicle with no settings. Continuous signals are interpolated between simulation ticks, so a
50 Hz message between 20 Hz ticks still changes from frame to frame.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from importlib import resources
from typing import Any

import cantools
import numpy as np
from cantools.database.namedsignalvalue import NamedSignalValue

from ..errors import BadInput
from ..sequence.records import CanFrame
from .ego import EgoState

CHANNEL = "can0"
JITTER_NS = 300_000  # ±0.3 ms timing jitter per frame
KMH = 3.6
GEARS = {"P": 0, "R": 1, "N": 2, "D": 3}
IGNITIONS = {"OFF": 0, "ACC": 1, "ON": 2, "START": 3}


@dataclass(frozen=True)
class MessageSpec:
    name: str
    period_ns: int
    phase_ns: int  # first frame after a whole period boundary
    checked: bool  # has COUNTER and CHECKSUM


MESSAGES = (
    MessageSpec("WHEEL_SPEEDS", 20_000_000, 1_000_000, False),
    MessageSpec("IMU", 20_000_000, 7_000_000, True),
    MessageSpec("STEERING", 20_000_000, 13_000_000, True),
    MessageSpec("GEAR_PEDALS", 50_000_000, 4_000_000, True),
    MessageSpec("IGNITION", 100_000_000, 31_000_000, True),
    MessageSpec("BATTERY", 1_000_000_000, 271_000_000, True),
)


@functools.lru_cache(maxsize=1)
def load_dbc() -> cantools.database.can.Database:
    """The vehicle's DBC, shipped with the package."""
    text = resources.files(__package__).joinpath("vehicle.dbc").read_text()
    return cantools.database.load_string(text, database_format="dbc")


def checksum(frame_id: int, data: bytes) -> int:
    return 0xFF - ((sum(data[:7]) + (frame_id & 0xFF) + (frame_id >> 8)) & 0xFF)


def signals(name: str, s: EgoState, steer_rate: float = 0.0) -> dict[str, Any]:
    """The physical signal values of message `name` for ego state s (steer_rate in rad/s)."""
    if name == "WHEEL_SPEEDS":
        fl, fr, rl, rr = s.wheel_speeds()
        return {"WheelSpeedFL": fl * KMH, "WheelSpeedFR": fr * KMH, "WheelSpeedRL": rl * KMH,
                "WheelSpeedRR": rr * KMH}
    if name == "IMU":
        return {"YawRate": s.yaw_rate, "LatAccel": s.speed * s.yaw_rate, "LongAccel": s.accel}
    if name == "STEERING":
        return {"SteeringAngle": math.radians(s.steering_wheel_deg), "SteeringRate": steer_rate}
    if name == "GEAR_PEDALS":
        return {"Gear": GEARS[s.gear], "BrakePressed": int(s.brake),
                "AccelPedal": float(np.clip(s.accel / 2.5 * 100.0, 0.0, 100.0)) if s.gear == "D" else 0.0,
                "VehicleSpeed": abs(s.speed)}
    if name == "IGNITION":
        return {"Ignition": int(s.ignition in ("ON", "START")), "IgnitionState": IGNITIONS[s.ignition],
                "ParkingBrake": int(s.gear == "P")}
    if name == "BATTERY":
        state = (3 if s.soc >= 99.9 else 1) if s.charging else 0
        return {"StateOfCharge": s.soc, "PackVoltage": s.battery_v, "PackCurrent": s.battery_a,
                "Charging": int(s.charging and s.soc < 99.9), "ChargingState": state,
                "ChargerPlugged": int(s.charging)}
    raise KeyError(name)


def _clip(msg: Any, values: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for sig in msg.signals:
        if sig.name in values:
            v = values[sig.name]
            out[sig.name] = min(max(float(v), sig.minimum), sig.maximum) if isinstance(v, float) else v
    return out


class VehicleCan:
    """Emits the frames due in a time window, from the ego states at the window's two ends."""

    def __init__(self, rng: np.random.Generator, channel: str = CHANNEL) -> None:
        self.rng = rng
        self.channel = channel
        db = load_dbc()
        self._msgs = [(spec, db.get_message_by_name(spec.name)) for spec in MESSAGES]
        self._counters = {spec.name: 0 for spec in MESSAGES}

    def frames(self, t0_ns: int, t1_ns: int, s0: EgoState, s1: EgoState) -> list[CanFrame]:
        """Frames with timestamps in (t0_ns, t1_ns], in time order."""
        out: list[tuple[int, int, CanFrame]] = []
        span = max(t1_ns - t0_ns, 1)
        steer_rate = math.radians(s1.steering_wheel_deg - s0.steering_wheel_deg) / (span / 1e9)
        for order, (spec, msg) in enumerate(self._msgs):
            first = (t0_ns - spec.phase_ns) // spec.period_ns + 1
            t = spec.phase_ns + first * spec.period_ns
            while t <= t1_ns:
                f = (t - t0_ns) / span
                values = signals(spec.name, _interpolate(s0, s1, f), steer_rate)
                data = self._encode(spec, msg, values)
                jitter = int(self.rng.integers(-JITTER_NS, JITTER_NS + 1))
                stamp = min(max(t + jitter, t0_ns + 1), t1_ns)
                out.append((stamp, order, CanFrame(stamp, msg.frame_id, data, channel=self.channel)))
                t += spec.period_ns
        out.sort(key=lambda x: (x[0], x[1]))
        return [f for _, _, f in out]

    def _encode(self, spec: MessageSpec, msg: Any, values: dict[str, Any]) -> bytes:
        values = _clip(msg, values)
        if spec.checked:
            values["Counter"] = self._counters[spec.name]
            values["Checksum"] = 0
            self._counters[spec.name] = (self._counters[spec.name] + 1) % 16
        data = bytearray(msg.encode(values, scaling=True, strict=False))
        if spec.checked:
            data[7] = checksum(msg.frame_id, bytes(data))
        return bytes(data)


def decode(frame: CanFrame) -> tuple[str, dict[str, Any]]:
    """(message name, signals) of a frame of this vehicle, choices as their names ("P", "ON");
    an unknown id, a wrong length or a bad checksum is BadInput."""
    db = load_dbc()
    try:
        msg = db.get_message_by_frame_id(frame.arbitration_id)
    except KeyError:
        raise BadInput(f"CAN id 0x{frame.arbitration_id:X} is not in the vehicle DBC") from None
    if len(frame.data) != msg.length:
        raise BadInput(f"CAN frame {msg.name} has {len(frame.data)} bytes, the DBC says {msg.length}")
    values = msg.decode(frame.data, decode_choices=True)
    if "Checksum" in values and values["Checksum"] != checksum(msg.frame_id, frame.data):
        raise BadInput(f"CAN frame {msg.name} at {frame.timestamp_ns} ns fails its checksum")
    return msg.name, {k: (str(v) if isinstance(v, NamedSignalValue) else v) for k, v in values.items()}


def _interpolate(a: EgoState, b: EgoState, f: float) -> EgoState:
    """Continuous signals linearly between a and b; discrete ones (gear, ignition, charging) from b."""
    if f >= 1.0:
        return b
    lerp = lambda x, y: x + (y - x) * f  # noqa: E731
    return EgoState(t=lerp(a.t, b.t), x=lerp(a.x, b.x), y=lerp(a.y, b.y), yaw=lerp(a.yaw, b.yaw),
                    speed=lerp(a.speed, b.speed), accel=lerp(a.accel, b.accel), yaw_rate=lerp(a.yaw_rate, b.yaw_rate),
                    curvature=lerp(a.curvature, b.curvature), gear=b.gear, ignition=b.ignition,
                    soc=lerp(a.soc, b.soc), battery_v=lerp(a.battery_v, b.battery_v),
                    battery_a=lerp(a.battery_a, b.battery_a), charging=b.charging, brake=b.brake)
