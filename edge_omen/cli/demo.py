"""`edge-omen demo`: the README's main command, the whole story on the simulated world (edge_omen/demo.py)."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import Any

from .output import add_json_flag, emit

NAME = "demo"
AUDIENCE = "start"
HELP = "run the end-to-end demonstration on the simulated world"


def add_parser(sub: argparse._SubParsersAction) -> None:
    from ..demo import SIZES

    p = sub.add_parser(NAME, description=HELP + ": a fleet provisions a simulated vehicle, pushes a pedestrian "
                       "pack, and the vehicle learns it while parked without forgetting its cars")
    p.add_argument("--workdir", type=Path, default=Path("demo-out"), help="where the demo writes (default: demo-out)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", dest="size", action="store_const", const="quick",
                      help=f"a smaller run (about {SIZES['quick'].expected_minutes} minutes on a 2-core AMD EPYC)")
    size.add_argument("--tiny", dest="size", action="store_const", const="tiny",
                      help="a pipeline check with an untrained tiny model (the numbers mean nothing)")
    p.set_defaults(size="full")
    add_json_flag(p)
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from ..demo import SIZES, run_demo

    size = SIZES[args.size]
    say = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    say(f"edge-omen demo ({size.name}, about {size.expected_minutes} minutes on a 2-core AMD EPYC, longer on slower "
        f"CPUs); writing to {args.workdir}")
    previous = signal.signal(signal.SIGTERM, _stop)  # like Ctrl-C: the vehicle shuts down, the trainer checkpoints
    try:
        result = run_demo(args.workdir, size, say=say)
    finally:
        signal.signal(signal.SIGTERM, previous)
    emit(args, result, _text)
    return 0


def _stop(signum: int, frame: object) -> None:
    from ..errors import Interrupted

    raise Interrupted("the demo was stopped by SIGTERM; its vehicle was shut down", "run it again to start over")


def _text(r: dict[str, Any]) -> str:
    from ..demo import table_markdown

    gate = r.get("gate") or {}
    lines = [
        "",
        (f"committed model {r['model']['version']} ({', '.join(r['model']['classes'])})" if r["committed"] else
         f"the vehicle refused model {r['model']['version']} and drives on {r['active']}: {r['refused_because']}")
        + f"; replay buffer {r['buffer']['size']} of {r['buffer']['target']} drives; {r['wall_s'] / 60:.1f} min",
        f"gate: {'passed' if gate.get('passed') else 'failed'}; trial: "
        f"{'not run' if r.get('trial') is None else 'passed' if r['trial'].get('passed') else 'failed'}",
        "",
        "mAP_f on the held-out test drives (percent; FPP: car points lost against the base model):",
        table_markdown(r["table"]),
        "bird's-eye views (ground truth filled, predictions outlined with their forecast modes):",
        *[f"  {p}" for p in r["pictures"]],
        f"the table: {Path(r['workdir']) / 'table.md'}; everything: {Path(r['workdir']) / 'result.json'}",
        "",
        "what happened on the vehicle:",
        *[f"  {c}" for c in r["inspect"]],
    ]
    return "\n".join(lines)
