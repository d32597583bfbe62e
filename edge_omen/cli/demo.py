"""`edge-omen demo`: the README's main command (grows with the project)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..sequence.info import sequence_info
from ..sequence.sample import write_sample_sequence
from .output import add_json_flag, emit
from .seq import _info_text

NAME = "demo"
AUDIENCE = "start"
HELP = "run the end-to-end demonstration on the simulated world"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    p.add_argument("--workdir", type=Path, default=Path("demo-out"), help="where the demo writes (default: demo-out)")
    add_json_flag(p)
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    args.workdir.mkdir(parents=True, exist_ok=True)
    path = write_sample_sequence(args.workdir / "sample.mcap")
    emit(args, sequence_info(path), _info_text)
    return 0
