"""The nuScenes devkit, behind a process boundary: find its environment, run `devkit_runner.py` in it.

The devkit pins numpy < 2 and brings its own OpenCV, so it lives in its own virtual environment
(`make nuscenes-env` makes `.venv-nuscenes` beside the checkout). Its interpreter is
$EDGE_OMEN_NUSCENES_PYTHON if set, else `.venv-nuscenes/bin/python` in the current directory or in the
checkout this package runs from. Requests and answers are JSON (devkit_runner.py documents them).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

from ...errors import BadInput, Unavailable

ENV_VAR = "EDGE_OMEN_NUSCENES_PYTHON"
VENV_DIR = ".venv-nuscenes"
RUNNER = Path(__file__).with_name("devkit_runner.py")
DEFAULT_TIMEOUT_S = 900.0
_HINT = f"run `make nuscenes-env` in the checkout, or point {ENV_VAR} at a Python with nuscenes-devkit >= 1.2"


def devkit_python() -> Path | None:
    """The devkit environment's interpreter, or None where there is none."""
    explicit = os.environ.get(ENV_VAR)
    if explicit:
        return Path(explicit)
    for root in (Path.cwd(), Path(__file__).resolve().parents[3]):
        candidate = root / VENV_DIR / "bin" / "python"
        if candidate.exists():
            return candidate
    return None


def require_python() -> Path:
    py = devkit_python()
    if py is None:
        raise Unavailable("the nuScenes devkit environment is not installed", _HINT)
    if not os.access(py, os.X_OK):
        raise Unavailable(f"{py} (the nuScenes devkit's Python) is not executable", _HINT)
    return py


def run_devkit(dataroot: str | Path | None, version: str | None, tasks: list[dict[str, Any]],
               timeout_s: float = DEFAULT_TIMEOUT_S) -> list[Any]:
    """Run tasks with the devkit (one process, the dataset loaded once) -> one result per task."""
    py = require_python()
    request = {"dataroot": None if dataroot is None else str(Path(dataroot).resolve()), "version": version,
               "tasks": tasks}
    try:
        proc = subprocess.run([str(py), str(RUNNER)], input=json.dumps(request), capture_output=True, text=True,
                              timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        raise Unavailable(f"the nuScenes devkit did not answer within {timeout_s:.0f} s") from None
    except OSError as e:
        raise Unavailable(f"cannot start {py}: {e.strerror}", _HINT) from None
    lines = proc.stdout.strip().splitlines()
    try:
        answer = json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise Unavailable(f"the nuScenes devkit runner failed (exit {proc.returncode}): {tail}", _HINT) from None
    if not answer.get("ok"):
        if str(answer.get("error", "")).startswith(("ModuleNotFoundError", "ImportError")):
            raise Unavailable(f"{py} cannot run the devkit: {answer['error']}", _HINT)
        raise BadInput(f"the nuScenes devkit refused the data: {answer.get('error')}",
                       "see the devkit's message; the dataset or result files do not fit it")
    return list(answer["results"])
