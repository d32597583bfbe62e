"""How commands print results: one JSON document with --json, otherwise text for a person."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, Callable


def emit(args: argparse.Namespace, result: Any, text: Callable[[Any], str]) -> None:
    if getattr(args, "json", False):
        json.dump(json_safe(result), sys.stdout, indent=2, sort_keys=False, default=str, allow_nan=False)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(text(result).rstrip("\n") + "\n")


def json_safe(x: Any) -> Any:
    """NaN and infinity (a metric not measured) as null: Python writes them as bare NaN, which is not
    JSON and which strict parsers (jq, JavaScript, Go) refuse."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


def add_json_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the result as one JSON document")


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError


def table(rows: list[list[Any]], header: list[str]) -> str:
    """A plain, aligned text table (no colour: output is often piped or logged)."""
    cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
