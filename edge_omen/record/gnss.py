"""Ego pose from an NMEA 0183 stream or log (GGA/RMC sentences, parsed with pynmea2).

Positions become a local east-north-up `map` frame anchored at the first fix (a tangent plane: fine
over the few kilometres of a drive); heading comes from RMC's course over ground, so it is only
meaningful while moving, and a stationary vehicle keeps its last heading.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pynmea2

from ..errors import BadInput
from ..sequence.records import Pose
from .samples import PoseSample

log = logging.getLogger("edge_omen.record.gnss")

EARTH_RADIUS_M = 6_378_137.0
MIN_SPEED_FOR_HEADING_MPS = 0.5


class NmeaPose:
    def __init__(self, sink: Callable[[PoseSample], object]) -> None:
        self.sink = sink
        self.origin: tuple[float, float, float] | None = None
        self.yaw = 0.0
        self.alt = 0.0
        self.date: dt.date | None = None
        self.bad_lines = 0
        self.samples = 0

    def feed(self, line: str, receive_ns: int | None = None) -> PoseSample | None:
        """One NMEA line -> a pose sample (RMC with a valid fix), or None."""
        try:
            msg = pynmea2.parse(line.strip())
        except pynmea2.ParseError:
            self.bad_lines += 1
            return None
        if isinstance(msg, pynmea2.types.talker.GGA):
            if msg.altitude is not None:
                self.alt = float(msg.altitude)
            return None
        if not isinstance(msg, pynmea2.types.talker.RMC) or msg.status != "A":
            return None
        self.date = msg.datestamp or self.date
        lat, lon = float(msg.latitude), float(msg.longitude)
        if self.origin is None:
            self.origin = (lat, lon, self.alt)
        lat0, lon0, alt0 = self.origin
        east = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        north = math.radians(lat - lat0) * EARTH_RADIUS_M
        speed = float(msg.spd_over_grnd or 0.0) * 0.514444  # knots
        if msg.true_course is not None and speed >= MIN_SPEED_FOR_HEADING_MPS:
            self.yaw = math.radians(90.0 - float(msg.true_course))  # course: from north, clockwise
        if receive_ns is None:
            if self.date is None or msg.timestamp is None:
                return None
            stamp = dt.datetime.combine(self.date, msg.timestamp)
            if stamp.tzinfo is None:
                stamp = stamp.replace(tzinfo=dt.timezone.utc)
            receive_ns = int(stamp.timestamp() * 1e9)
        sample = PoseSample(receive_ns, Pose.from_xy_yaw(east, north, self.yaw, self.alt - alt0), "gnss")
        self.sink(sample)
        self.samples += 1
        return sample


class NmeaSource:
    """A log file (its own timestamps) or a serial device (receive time) of NMEA sentences."""

    def __init__(self, path: str, sink: Callable[[PoseSample], object], clock: Callable[[], int] = time.time_ns
                 ) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BadInput(f"NMEA source not found: {self.path}", "set [pose] nmea to a log file or serial device")
        self.live = self.path.is_char_device()
        self.parser = NmeaPose(sink)
        self.clock = clock

    def run(self, stop: threading.Event) -> None:
        with open(self.path, "r", errors="replace") as f:
            for line in f:
                if stop.is_set():
                    break
                self.parser.feed(line, self.clock() if self.live else None)
