"""`edge-omen jobs`: the incremental steps — queued, running, preempted, done — and cancelling one."""

from __future__ import annotations

import argparse
import dataclasses

from ..config import load_config
from .output import add_json_flag, emit, table

NAME = "jobs"
AUDIENCE = "engineer"
HELP = "incremental steps: ls, show, cancel"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="jobs_command", required=True, metavar="SUBCOMMAND")
    ls = s.add_parser("ls", help="every incremental step: pack, state, phase, progress, attempts, model")
    ls.set_defaults(func=cmd_ls)
    show = s.add_parser("show", help="one step: every field of its record (result and error included)")
    show.add_argument("job", type=int)
    show.set_defaults(func=cmd_show)
    cancel = s.add_parser("cancel", help="give up a queued or preempted step (a running one: stop it first)")
    cancel.add_argument("job", type=int)
    cancel.add_argument("--reason", default="cancelled by an operator")
    cancel.set_defaults(func=cmd_cancel)
    for sp in (ls, show, cancel):
        add_json_flag(sp)


def _jobs(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from ..daemon.trainer import jobs_for
    from ..store.store import Store

    cfg = load_config(args.config, overrides=args.overrides)
    store = Store.from_config(cfg, must_exist=True)
    return store, jobs_for(cfg, store)


def cmd_ls(args: argparse.Namespace) -> int:
    store, jobs = _jobs(args)
    with store:
        rows = [dataclasses.asdict(j) for j in jobs.all()]
    emit(args, rows, lambda rs: table([[r["id"], r["pack_id"], r["state"], r["phase"] or "-", f"{r['progress']:.0%}",
                                        r["attempts"], r["model"] or "-"] for r in rs],
                                      ["job", "pack", "state", "phase", "progress", "attempts", "model"])
         if rs else "(no jobs)")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    store, jobs = _jobs(args)
    with store:
        d = dataclasses.asdict(jobs.get(args.job))
    emit(args, d, lambda d: "\n".join(f"{k}: {v}" for k, v in d.items()))
    return 0


def cmd_cancel(args: argparse.Namespace) -> int:
    from ..errors import BadInput

    store, jobs = _jobs(args)
    with store:
        if jobs.get(args.job).state == "running":
            raise BadInput(f"job {args.job} is running", "stop the daemon's trainer first (it is preempted when "
                                                          "the vehicle drives)")
        d = dataclasses.asdict(jobs.cancel(args.job, args.reason))
    emit(args, d, lambda d: f"job {d['id']} cancelled")
    return 0
