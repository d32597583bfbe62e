"""Argument types more than one command shares (argparse turns their refusals into usage errors, exit 2)."""

from __future__ import annotations

import argparse


def class_list(text: str) -> tuple[str, ...]:
    """`--classes car,pedestrian` -> the names in order; refuses an empty list and a name given twice."""
    names = tuple(n for n in (c.strip() for c in text.split(",")) if n)
    if not names:
        raise argparse.ArgumentTypeError("names no class (comma-separated names, e.g. car,pedestrian)")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"names {', '.join(twice)} more than once")
    return names
