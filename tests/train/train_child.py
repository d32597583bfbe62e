"""Running `edge-omen train` in a child process (its own VmHWM, its own signals) and reading its records."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from child_env import child_env


def train_argv(data: Path | list[Path], out: Path, *extra: object) -> list[str]:
    files = data if isinstance(data, list) else [data]
    return [sys.executable, "-m", "edge_omen", "train", "--data", *map(str, files), "--classes", "car,pedestrian",
            "--out", str(out), "--threads", "1", "--json", *map(str, extra)]


def run_train(data: Path | list[Path], out: Path, *extra: object, timeout: float = 300) -> tuple[int, list[dict], str]:
    """-> (exit code, JSON records, stderr)."""
    p = subprocess.run(train_argv(data, out, *extra), capture_output=True, text=True, env=child_env(), timeout=timeout)
    return p.returncode, [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")], p.stderr


def weights(path: Path) -> dict:
    import torch

    return torch.load(path, weights_only=True)["state_dict"]
