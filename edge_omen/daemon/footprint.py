"""What the service keeps on disk beside the store, by area, for `status`: each area has its bound
(docs/architecture.md, "Rules the code keeps"), and this is where an operator sees that it holds."""

from __future__ import annotations

from typing import Any

from ..packs.quarantine import Quarantine
from ..store.store import folder_bytes


def footprint(cfg: Any) -> dict[str, Any]:
    state = cfg.paths.state_dir.expanduser()
    models = state / "models"
    versions = [p for p in models.glob("v[0-9]*") if p.is_dir()] if models.is_dir() else []
    q = Quarantine.from_config(cfg.packs)
    return {"models": {"versions": len(versions), "bytes": folder_bytes(models), "keep": cfg.daemon.keep_models},
            "jobs_bytes": folder_bytes(state / "jobs"),
            "refused_packs": {"packs": len(q.entries()), "bytes": folder_bytes(q.folder), "max_packs": q.max_packs,
                              "max_bytes": q.max_bytes}}
