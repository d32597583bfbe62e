"""The environment of an `edge-omen` child process a test starts: this checkout first on the path, one
OpenMP thread (the suite runs a worker per core), and no warnings in the output a test reads."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
