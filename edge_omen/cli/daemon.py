"""`edge-omen daemon` (the vehicle service) and `edge-omen trainer` (its step runner)."""

from __future__ import annotations

import argparse

from ..config import load_config

NAME = "daemon"
AUDIENCE = "vehicle"
HELP = "the vehicle service: record, take in packs, run steps while parked (systemd Type=notify)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP + "; SIGTERM stops cleanly, SIGHUP reloads the configuration")
    p.set_defaults(func=cmd_daemon)
    t = sub.add_parser("trainer", description="run the queued incremental step (started by the daemon or by "
                                              "edge-omen-trainer.service); exits 75 when preempted, resumable")
    t.add_argument("--job", type=int, help="the job to run (default: the running or next runnable one)")
    t.set_defaults(func=cmd_trainer)


def cmd_daemon(args: argparse.Namespace) -> int:
    from ..daemon.service import Daemon

    cfg = load_config(args.config, overrides=args.overrides)
    return Daemon(cfg, args.config, args.overrides).run()


def cmd_trainer(args: argparse.Namespace) -> int:
    from ..daemon.trainer import main

    return main(load_config(args.config, overrides=args.overrides), args.job)
