"""Helpers for the dataset tests: the export's version and split, reading and writing its tables."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

VERSION = "v1.0-trainval"
SPLIT = "edge_omen"


def read_table(root: Path, name: str) -> list[dict[str, Any]]:
    return json.loads((root / VERSION / f"{name}.json").read_text())


def write_table(root: Path, name: str, rows: list[dict[str, Any]]) -> None:
    (root / VERSION / f"{name}.json").write_text(json.dumps(rows))
