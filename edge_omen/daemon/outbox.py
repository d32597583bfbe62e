"""Reports for the fleet: one JSON file per pack in the outbox, for whatever transport collects them.

Each report is rewritten atomically as the pack moves on (accepted, step result, gate scores, model
version), so a collector never reads half a file and always finds the latest word.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from .. import durable


def report(outbox: Path, name: str, body: dict[str, Any], vehicle: str) -> Path:
    folder = durable.make_dirs(outbox)
    path = folder / f"{name}.json"
    durable.atomic_write_json(path, {"vehicle": vehicle, "written_ns": time.time_ns(), **body})
    return path
