"""`edge-omen record`: run the drive recorder alone (the daemon embeds the same recorder)."""

from __future__ import annotations

import argparse
import dataclasses
import signal
import threading
from typing import Any

from ..config import load_config
from ..errors import EXIT_INTERNAL, EXIT_IO, EXIT_OK, EdgeOmenError
from ..record.recorder import skipped_note
from ..record.run import open_session, run_session
from .arguments import positive
from .output import add_json_flag, emit, human_bytes

NAME = "record"
AUDIENCE = "vehicle"
HELP = "record drives (cameras, CAN, pose) into the bounded store"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP + "; SIGTERM or Ctrl-C finishes the open sequence and exits")
    p.add_argument("--duration", type=positive, metavar="S", help="stop after S seconds (default: until stopped)")
    add_json_flag(p)
    p.set_defaults(func=cmd_record)


def cmd_record(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, overrides=args.overrides)
    session = open_session(cfg)
    stop = threading.Event()
    failures: list[tuple[str, int]] = []  # what failed, and the exit code it stands for

    def failed(name: str, e: BaseException) -> None:
        failures.append((f"{name}: {e}", e.exit_code if isinstance(e, EdgeOmenError) else EXIT_INTERNAL))
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        run_session(session, stop, args.duration, on_source_error=failed)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        session.store.close()
    stats = dataclasses.asdict(session.recorder.stats)
    result: dict[str, Any] = {"startup": dataclasses.asdict(session.startup), "stats": stats,
                              "source_errors": [text for text, _ in failures], "pose_source": cfg.pose.source,
                              "skipped": skipped_note(session.recorder.stats, cfg.pose.source)}
    emit(args, result, _text)
    if failures:  # what was recorded is kept; a script still learns a source failed
        return failures[0][1]
    if stats["disk_errors"]:  # ... or that the store could not take everything (the last error is in the stats)
        return EXIT_IO
    return EXIT_OK


def _text(r: dict[str, Any]) -> str:
    s = r["stats"]
    lines = [f"recorded {s['sequences_finished']} sequences ({human_bytes(s['bytes_finished'])}), "
             f"{s['keyframes']} keyframes, {s['frames_written']} frames, {s['can_written']} CAN frames",
             f"dropped {s['frames_dropped']} camera frames and {s['can_dropped']} CAN frames; "
             f"{s['disk_errors']} disk errors"]
    if s["samples_paused"]:
        lines.append(f"paused while the vehicle stood in park: {s['samples_paused']} samples let go "
                     "(record.while_parked = true keeps them)")
    if r["skipped"]:
        lines.append(r["skipped"])
    if r["startup"]["recovered"]:
        lines.append("recovered at start-up: " + ", ".join(f"{x['id']} ({x['keyframes']} keyframes)"
                                                         for x in r["startup"]["recovered"]))
    lines += [f"source failed: {e}" for e in r["source_errors"]]
    if s["disk_errors"]:
        lines.append(f"last disk error: {s['last_error']}")
    return "\n".join(lines)
