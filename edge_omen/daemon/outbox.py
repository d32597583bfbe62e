"""Reports for the fleet: one JSON file per pack in the outbox, for whatever transport collects them.

Each report is rewritten atomically as the pack moves on (accepted, step result, gate scores, model
version), so a collector never reads half a file and always finds the latest word. Reports of refused
files are named for the file, which anyone who can write the inbox chooses, so while no transport
collects them only the newest `keep` stay (`trim_rejections`); a pack's own reports are as many as the
packs that were accepted.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from .. import durable

REJECTED_PREFIX = "rejected-"


def report(outbox: Path, name: str, body: dict[str, Any], vehicle: str) -> Path:
    folder = durable.make_dirs(outbox)
    path = folder / f"{name}.json"
    durable.atomic_write_json(path, {"vehicle": vehicle, "written_ns": time.time_ns(), **body})
    return path


def report_rejection(outbox: Path, file_name: str, body: dict[str, Any], vehicle: str, keep: int) -> Path:
    """The report of a refused inbox file, then the oldest refusal reports beyond `keep` removed."""
    path = report(outbox, REJECTED_PREFIX + file_name, body, vehicle)
    trim_rejections(outbox, keep)
    return path


def trim_rejections(outbox: Path, keep: int) -> None:
    """Remove all but the newest `keep` refusal reports (by modification time)."""
    reports = []
    for p in outbox.glob(REJECTED_PREFIX + "*.json"):
        try:
            reports.append((p.stat().st_mtime_ns, p.name, p))
        except FileNotFoundError:  # a collector took it meanwhile
            continue
    reports.sort(reverse=True)
    for _, _, p in reports[keep:]:
        p.unlink(missing_ok=True)
