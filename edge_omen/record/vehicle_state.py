"""Vehicle state (speed, yaw rate, gear, ignition, charging) decoded from raw CAN with a DBC (cantools).

Which signals carry what is configuration ([can] *_signal): any DBC works once its names are given.
The state is what the daemon's "parked" rule and the odometry pose are computed from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import cantools

from ..config import CanConfig
from ..errors import BadInput
from ..sequence.records import CanFrame

_FIELDS = {"speed": "speed_signal", "yaw_rate": "yaw_rate_signal", "steering": "steering_signal",
           "gear": "gear_signal", "ignition": "ignition_signal", "charging": "charging_signal",
           "soc": "soc_signal"}


@dataclass(frozen=True)
class VehicleState:
    t_ns: int = 0
    speed_mps: float | None = None
    yaw_rate_rps: float | None = None
    steering_rad: float | None = None
    gear: str | None = None  # P, R, N, D
    ignition: bool | None = None
    charging: bool | None = None
    soc: float | None = None  # state of charge, 0..1


def default_dbc() -> Path:
    return Path(__file__).resolve().parents[1] / "sim" / "vehicle.dbc"


class VehicleStateDecoder:
    def __init__(self, cfg: CanConfig) -> None:
        path = Path(cfg.dbc) if cfg.dbc else default_dbc()
        try:
            self.db = cantools.database.load_file(str(path), strict=False)
        except FileNotFoundError:
            raise BadInput(f"DBC file not found: {path}", "set [can] dbc") from None
        except (cantools.database.UnsupportedDatabaseFormatError, ValueError) as e:
            raise BadInput(f"{path} is not a usable DBC: {e}") from None
        by_signal = {sig.name: msg for msg in self.db.messages for sig in msg.signals}
        self.fields: dict[int, list[tuple[str, str]]] = {}  # frame id -> [(state field, signal)]
        for field_name, cfg_key in _FIELDS.items():
            signal = getattr(cfg, cfg_key)
            if signal not in by_signal:
                raise BadInput(f"{path} has no signal {signal!r} ([can] {cfg_key})",
                               f"signals in it: {', '.join(sorted(by_signal)) or 'none'}")
            msg = by_signal[signal]
            self.fields.setdefault(msg.frame_id, []).append((field_name, signal))
        self.state = VehicleState()
        self.errors = 0

    def feed(self, frame: CanFrame) -> VehicleState | None:
        """Update from one frame; returns the new state if the frame carried any of it."""
        wanted = self.fields.get(frame.arbitration_id)
        if not wanted or frame.is_remote_frame or frame.is_error_frame:
            return None
        try:
            values = self.db.decode_message(frame.arbitration_id, frame.data, decode_choices=True)
        except (cantools.database.DecodeError, KeyError, ValueError):
            self.errors += 1
            return None
        update: dict[str, object] = {"t_ns": frame.timestamp_ns}
        for field_name, signal in wanted:
            v = values.get(signal)
            if v is None:
                continue
            if field_name == "gear":
                update["gear"] = str(v)
            elif field_name in ("ignition", "charging"):
                update[field_name] = bool(int(v.value if hasattr(v, "value") else v))
            elif field_name == "soc":
                update["soc"] = float(v) / 100.0
            else:
                x = float(v)
                if not math.isfinite(x):
                    continue
                update[{"speed": "speed_mps", "yaw_rate": "yaw_rate_rps", "steering": "steering_rad"}[field_name]] = x
        self.state = replace(self.state, **update)  # type: ignore[arg-type]
        return self.state
