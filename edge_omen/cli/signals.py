"""SIGINT / SIGTERM as a request to stop at the next safe point (after the current optimiser step)."""

from __future__ import annotations

import signal
import sys
import threading
from typing import Callable


def stop_on_signals(stop: threading.Event) -> Callable[[], None]:
    """SIGINT and SIGTERM set `stop` (the work checks it, saves its state and exits 75); returns the undo."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum: int, frame: object) -> None:
        sys.stderr.write(f"edge-omen: {signal.Signals(signum).name}: stopping after the current step\n")
        stop.set()

    if threading.current_thread() is threading.main_thread():
        for s in old:
            signal.signal(s, handler)

    def undo() -> None:
        if threading.current_thread() is threading.main_thread():
            for s, h in old.items():
                signal.signal(s, h)

    return undo
