"""`edge-omen config`: show the effective configuration, or check a file."""

from __future__ import annotations

import argparse
from typing import Any

from ..config import config_to_dict, load_config
from .output import add_json_flag, emit

NAME = "config"
AUDIENCE = "start"
HELP = "show the effective configuration (file, environment and --set applied)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP + "; exits 78 if it is invalid")
    add_json_flag(p)
    p.set_defaults(func=cmd_config)


def cmd_config(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, overrides=args.overrides)
    emit(args, config_to_dict(cfg), _toml)
    return 0


def _toml(d: dict[str, dict[str, Any]]) -> str:
    out = []
    for section, values in d.items():
        out.append(f"[{section}]")
        for k, v in values.items():
            out.append(f"{k} = {_value(v)}")
        out.append("")
    return "\n".join(out)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return repr(v)
