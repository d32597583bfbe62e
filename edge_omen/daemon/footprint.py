"""What the service keeps on disk beside the store, by area, for `status`: each area has its bound
(docs/architecture.md, "Rules the code keeps"), and this is where an operator sees that it holds."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from ..packs.quarantine import Quarantine


def folder_bytes(path: Path) -> int:
    """Bytes of the files under `path` (0 if it is not there); a file that goes meanwhile is skipped."""
    total = 0
    for dirpath, _, names in os.walk(path):
        for n in names:
            try:
                total += os.lstat(os.path.join(dirpath, n)).st_size
            except OSError:
                pass
    return total


def footprint(cfg: Any) -> dict[str, Any]:
    state = cfg.paths.state_dir.expanduser()
    models = state / "models"
    versions = [p for p in models.glob("v[0-9]*") if p.is_dir()] if models.is_dir() else []
    q = Quarantine.from_config(cfg.packs)
    return {"models": {"versions": len(versions), "bytes": folder_bytes(models), "keep": cfg.daemon.keep_models},
            "jobs_bytes": folder_bytes(state / "jobs"),
            "refused_packs": {"packs": len(q.entries()), "bytes": folder_bytes(q.folder), "max_packs": q.max_packs,
                              "max_bytes": q.max_bytes}}
