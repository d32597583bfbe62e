"""The `--threads` flag of the commands that train: a fixed count, or `auto` (train/threads.py)."""

from __future__ import annotations

import argparse


def _count(text: str) -> int:
    if text == "auto":
        return 0
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a thread count nor 'auto'") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"{n} threads: give a positive count, or 'auto'")
    return n


def add_threads_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=_count, default=2, metavar="N|auto",
                   help="torch CPU threads (default 2: bit-repeatable); auto (or 0): as many as the cores "
                        "other processes leave free, re-read every few seconds, so a busy machine does not stall training")

