"""Argument types more than one command shares (argparse turns their refusals into usage errors, exit 2)."""

from __future__ import annotations

import argparse
import math
from typing import Any, Callable


def class_list(text: str) -> tuple[str, ...]:
    """`--classes car,pedestrian` -> the names in order; refuses an empty list and a name given twice."""
    names = tuple(n for n in (c.strip() for c in text.split(",")) if n)
    if not names:
        raise argparse.ArgumentTypeError("names no class (comma-separated names, e.g. car,pedestrian)")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"names {', '.join(twice)} more than once")
    return names


def number(kind: type = float, *, least: float | None = None, above: float | None = None,
           most: float | None = None) -> Callable[[str], Any]:
    """A numeric flag's type: finite (NaN and inf would pass every `<` check and then poison the run),
    at least `least` / greater than `above` / at most `most`."""
    def parse(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {'an integer' if kind is int else 'a number'}, not {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, not {text}")
        if least is not None and v < least:
            raise argparse.ArgumentTypeError(f"must be at least {least:g}, not {text}")
        if above is not None and v <= above:
            raise argparse.ArgumentTypeError(f"must be greater than {above:g}, not {text}")
        if most is not None and v > most:
            raise argparse.ArgumentTypeError(f"must be at most {most:g}, not {text}")
        return v
    return parse


count = number(int, least=1)  # how many of something: 1 or more
fraction = number(float, least=0.0, most=1.0)
positive = number(float, above=0.0)


def add_device_flag(p: argparse.ArgumentParser, what: str) -> None:
    """`--device`, resolved by train/device.py when the command runs (a missing GPU: exit 69)."""
    p.add_argument("--device", default="cpu", metavar="DEVICE",
                   help=f"where {what}: cpu, cuda (under torchrun: the GPU of LOCAL_RANK), cuda:N, or auto (a GPU "
                        "if torch sees one)")
