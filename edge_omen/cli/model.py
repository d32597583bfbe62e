"""`edge-omen model`: the model registry — versions, their gate and trial scores, promote and roll back."""

from __future__ import annotations

import argparse
import dataclasses

from ..config import load_config
from .output import add_json_flag, emit, table

NAME = "model"
AUDIENCE = "engineer"
HELP = "model versions: ls, show, promote, rollback (the active one is what the driving stack reads)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="model_command", required=True, metavar="SUBCOMMAND")
    ls = s.add_parser("ls", help="every version and its state")
    ls.set_defaults(func=cmd_ls)
    show = s.add_parser("show", help="one version: classes, source, scores, history")
    show.add_argument("version")
    show.set_defaults(func=cmd_show)
    pr = s.add_parser("promote", help="make a version active now (an operator's override: no gate)")
    pr.add_argument("version")
    pr.set_defaults(func=cmd_promote)
    rb = s.add_parser("rollback", help="return to the model the active one replaced")
    rb.add_argument("--reason", default="operator rollback")
    rb.set_defaults(func=cmd_rollback)
    for sp in (ls, show, pr, rb):
        add_json_flag(sp)


def _registry(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from ..daemon.trainer import registry_for

    return registry_for(load_config(args.config, overrides=args.overrides), must_exist=True)


def cmd_ls(args: argparse.Namespace) -> int:
    reg = _registry(args)
    active = reg.active_version()
    rows = [dataclasses.asdict(s) | {"active": s.version == active} for s in reg.slots()]
    emit(args, rows, lambda rs: table([[("* " if r["active"] else "  ") + r["version"], r["state"],
                                        ",".join(r["classes"]), r["parent"] or "-", r["reason"] or ""] for r in rs],
                                      ["version", "state", "classes", "parent", "reason"]) if rs else "(no models)")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    reg = _registry(args)
    slot = reg.slot(args.version)
    d = dataclasses.asdict(slot) | {"file": reg.problem(args.version) or "the file staged (SHA-256 matches)"}
    emit(args, d, lambda d: "\n".join(f"{k}: {v}" for k, v in d.items()))
    return 0


def cmd_promote(args: argparse.Namespace) -> int:
    slot = _registry(args).commit(args.version)
    emit(args, dataclasses.asdict(slot), lambda d: f"{d['version']} is active")
    return 0


def cmd_rollback(args: argparse.Namespace) -> int:
    now = _registry(args).rollback(args.reason)
    emit(args, {"active": now.version if now else None}, lambda d: f"rolled back; active: {d['active']}")
    return 0
