"""CAN sources through python-can: a live bus (any interface it supports) or a log replayed.

SocketCAN is what a vehicle uses; these machines have none, so tests use python-can's `virtual`
interface and log replay (candump .log, .asc, .blf — python-can picks the reader by suffix).
Every frame is passed on raw, with its own timestamp and flags.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import can

from ..config import CanConfig
from ..errors import BadInput, Unavailable
from ..sequence.records import CanFrame

log = logging.getLogger("edge_omen.record.can")


class _Forward(can.Listener):
    def __init__(self, sink: Callable[[CanFrame], object]) -> None:
        self.sink = sink
        self.frames = 0

    def on_message_received(self, msg: can.Message) -> None:
        self.sink(CanFrame.from_can(msg))
        self.frames += 1

    def on_error(self, exc: Exception) -> None:
        log.error("event=can_error error=%r", exc)


class CanBusSource:
    def __init__(self, cfg: CanConfig, sink: Callable[[CanFrame], object]) -> None:
        self.cfg = cfg
        self.listener = _Forward(sink)
        self.listening = threading.Event()  # frames sent on the bus before this is set are not seen

    @property
    def frames(self) -> int:
        return self.listener.frames

    def run(self, stop: threading.Event) -> None:
        try:
            bus = can.Bus(interface=self.cfg.interface, channel=self.cfg.channel, bitrate=self.cfg.bitrate,
                          fd=self.cfg.fd)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise Unavailable(f"CAN bus {self.cfg.interface}:{self.cfg.channel} cannot be opened: {e}",
                              "check [can] interface and channel, and that the interface is up") from None
        notifier = can.Notifier(bus, [self.listener], timeout=0.1)
        self.listening.set()
        try:
            stop.wait()
        finally:
            notifier.stop()
            bus.shutdown()


class CanReplaySource:
    """Replays a log with its own timestamps, at the log's pace or as fast as possible."""

    def __init__(self, cfg: CanConfig, sink: Callable[[CanFrame], object]) -> None:
        self.path = Path(cfg.replay_log)
        if not self.path.exists():
            raise BadInput(f"CAN replay log not found: {self.path}")
        if self.path.suffix.lower() not in (".log", ".asc", ".blf", ".trc", ".csv", ".mf4"):
            raise BadInput(f"CAN replay log {self.path} has an unknown format",
                           "use candump .log, .asc or .blf")
        self.realtime = cfg.replay_realtime
        self.listener = _Forward(sink)
        for _ in self._messages(realtime=False):  # a log that does not parse fails here, before recording starts
            break

    @property
    def frames(self) -> int:
        return self.listener.frames

    def _messages(self, realtime: bool) -> Iterator[can.Message]:
        """The log's frames; any parser failure (each python-can reader raises its own kinds) is BadInput."""
        def malformed(e: Exception, n: int) -> BadInput:
            return BadInput(f"CAN replay log {self.path} is malformed at frame {n + 1}: {type(e).__name__}: {e}",
                            "replay a log that candump, python-can or the vehicle's logger wrote")

        # ASC files keep absolute time only in their header; ask for it rather than times from zero
        extra = {"relative_timestamp": False} if self.path.suffix.lower() == ".asc" else {}
        try:
            reader = can.LogReader(str(self.path), **extra)
            it = iter(can.MessageSync(reader, timestamps=True) if realtime else reader)
        except Exception as e:  # noqa: BLE001 - untrusted file, parser-specific errors
            raise malformed(e, 0) from None
        n = 0
        try:
            while True:
                try:
                    msg = next(it)
                except StopIteration:
                    return
                except Exception as e:  # noqa: BLE001
                    raise malformed(e, n) from None
                yield msg
                n += 1
        finally:
            reader.stop()  # closes the file, also when the caller stops early

    def run(self, stop: threading.Event) -> None:
        for msg in self._messages(self.realtime):
            if stop.is_set():
                break
            self.listener.on_message_received(msg)


def make_can_source(cfg: CanConfig, sink: Callable[[CanFrame], object]) -> CanBusSource | CanReplaySource:
    return CanReplaySource(cfg, sink) if cfg.interface == "replay" else CanBusSource(cfg, sink)
