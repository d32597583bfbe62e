"""Metrics for node_exporter's textfile collector: one file, rewritten atomically every few seconds."""

from __future__ import annotations

import math
from pathlib import Path

from .. import durable

PREFIX = "edge_omen_"


def render(metrics: dict[str, tuple[str, float | dict[tuple[tuple[str, str], ...], float]]]) -> str:
    """{name: (help, value or {labels: value})} -> Prometheus text exposition format."""
    lines = []
    for name, (help_text, value) in sorted(metrics.items()):
        full = PREFIX + name
        lines.append(f"# HELP {full} {help_text}")
        lines.append(f"# TYPE {full} gauge")
        samples = value if isinstance(value, dict) else {(): value}
        for labels, v in sorted(samples.items()):
            tag = "{" + ",".join(f'{k}="{_escape(val)}"' for k, val in labels) + "}" if labels else ""
            lines.append(f"{full}{tag} {_number(v)}")
    return "\n".join(lines) + "\n"


def write(path: Path, metrics: dict[str, tuple[str, float | dict[tuple[tuple[str, str], ...], float]]]) -> None:
    durable.make_dirs(path.parent)
    durable.atomic_write(path, render(metrics))


def _escape(s: str) -> str:
    return s.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _number(v: float) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float) and math.isnan(v):
        return "NaN"
    return repr(float(v)) if isinstance(v, float) else str(int(v))
