"""What an accepted pack keeps on the vehicle besides sequences and label sets, under
`<store>/packs/<pack id>/`: its model (until provisioning has staged it into the registry), its
segmenter, its precomputed masks (until its step is over). Steps use the newest segmenter only, so
once a pack is finished its folder keeps that and nothing else; a vehicle that takes a pack a month
does not keep every pack's files.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

from ..store.store import Store

log = logging.getLogger("edge_omen.packs")


def pack_dir(store: Store, pack_id: str) -> Path:
    return store.packs_dir / pack_id


def newest_segmenter(store: Store) -> Path | None:
    """The newest segmenter any accepted pack delivered."""
    for pack_id, manifest in store.catalog.db.execute(
            "SELECT pack_id, manifest FROM packs WHERE state != 'ingesting' ORDER BY queued_ns DESC"):
        for f in json.loads(manifest).get("files", ()):
            if f["role"] == "segmenter":
                path = pack_dir(store, pack_id) / Path(f["path"]).name
                if path.exists():
                    return path
    return None


def tidy(store: Store) -> list[Path]:
    """Empty the folders of finished packs but for the newest segmenter; returns what was removed."""
    keep = newest_segmenter(store)
    removed = []
    for (pack_id,) in store.catalog.db.execute("SELECT pack_id FROM packs WHERE state IN ('done', 'failed')"):
        folder = pack_dir(store, pack_id)
        for p in sorted(folder.iterdir()) if folder.is_dir() else ():
            if p == keep:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()
    if removed:
        log.info("event=pack_files_removed files=%s", ",".join(str(p.relative_to(store.root)) for p in removed))
    return removed
