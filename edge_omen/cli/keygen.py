"""`edge-omen keygen`: an Ed25519 key pair for signing packs."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..packs import keys
from .output import add_json_flag, emit

NAME = "keygen"
AUDIENCE = "operator"
HELP = "make an Ed25519 signing key pair for packs"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP + " (private key mode 0600; give the .pub to vehicles' trust stores)")
    p.add_argument("--out", type=Path, required=True, help="directory for <key id>.key and <key id>.pub")
    add_json_flag(p)
    p.set_defaults(func=cmd_keygen)


def cmd_keygen(args: argparse.Namespace) -> int:
    kp = keys.generate(args.out)
    emit(args, {"key_id": kp.key_id, "private": str(kp.private_path), "public": str(kp.public_path)},
         lambda d: f"key {d['key_id']}: private {d['private']} (keep it secret), public {d['public']}")
    return 0
