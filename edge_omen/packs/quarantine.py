"""Refused packs, kept beside their reason for an engineer to look at, within a bound: a link that delivers
garbage, or anyone who can write to the inbox, must not be able to fill the vehicle's disk with it.

Each refusal is `<name>.reason.json` (`{"pack", "code", "reason", "at_ns", "bytes"}`) beside the pack file
`<name>`. Past `max_packs` refusals or `max_bytes` of pack files, the oldest go whole (file, reason and
catalog row); a pack larger than `max_bytes` on its own is not kept at all, and its reason says so.
"""

from __future__ import annotations

import errno
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import durable
from ..store.store import Store
from .manifest import PackRejected

log = logging.getLogger("edge_omen.packs")
REASON_SUFFIX = ".reason.json"


@dataclass(frozen=True)
class Quarantine:
    folder: Path
    max_bytes: int = 2 * 1024**3
    max_packs: int = 20

    @classmethod
    def from_config(cls, packs: Any) -> Quarantine:
        return cls(packs.quarantine_dir.expanduser(), packs.quarantine_max_bytes, packs.quarantine_max_packs)

    def keep(self, pack: Path, store: Store, e: PackRejected, now_ns: int) -> Path:
        """Move a refused pack out of the inbox (or drop it, if over the bound alone); returns where it went."""
        folder = durable.make_dirs(self.folder)
        dst = folder / pack.name
        n = 1
        while dst.exists() or _reason_file(dst).exists():
            dst = folder / f"{pack.name}.{n}"
            n += 1
        size = pack.stat().st_size if pack.exists() else 0
        reason: dict[str, Any] = {"pack": pack.name, "code": e.code, "reason": e.message, "at_ns": now_ns,
                                  "bytes": size}
        if size > self.max_bytes:
            reason["not_kept"] = f"{size} B is more than packs.quarantine_max_bytes ({self.max_bytes} B)"
        durable.atomic_write_json(_reason_file(dst), reason)
        if pack.exists():
            if "not_kept" in reason:
                durable.durable_unlink(pack)
            else:
                _move(pack, dst)
        with store.catalog.transaction():
            store.catalog.db.execute("INSERT INTO pack_rejections VALUES (?, ?, ?, ?)",
                                     (str(dst), e.code, e.message, now_ns))
        self.trim(store)
        return dst

    def entries(self) -> list[tuple[int, Path]]:
        """(refused at, pack path) for every refusal held, oldest first."""
        out = []
        for r in self.folder.glob(f"*{REASON_SUFFIX}") if self.folder.is_dir() else ():
            try:
                at = int(json.loads(r.read_bytes())["at_ns"])
            except (OSError, ValueError, KeyError, TypeError):
                at = 0  # unreadable: the first to go
            out.append((at, r.with_name(r.name[:-len(REASON_SUFFIX)])))
        return sorted(out)

    def trim(self, store: Store) -> list[Path]:
        """Drop the oldest refusals until the bound holds; returns the pack paths dropped."""
        entries = self.entries()
        held = sum(_size(p) for _, p in entries)
        dropped = []
        while entries and (len(entries) > self.max_packs or held > self.max_bytes):
            _, path = entries.pop(0)
            held -= _size(path)
            for f in (path, _reason_file(path)):
                if f.exists():
                    durable.durable_unlink(f)
            dropped.append(path)
        if dropped:
            with store.catalog.transaction() as db:
                db.executemany("DELETE FROM pack_rejections WHERE file = ?", [(str(p),) for p in dropped])
            log.info("event=quarantine_trimmed dropped=%d kept=%d bytes=%d", len(dropped), len(entries), held)
        return dropped


def _reason_file(path: Path) -> Path:
    return path.with_name(path.name + REASON_SUFFIX)


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except FileNotFoundError:
        return 0


def _move(pack: Path, dst: Path) -> None:
    try:
        durable.durable_replace(pack, dst)
    except OSError as err:
        if err.errno != errno.EXDEV:
            raise
        durable.atomic_copy(pack, dst)  # another filesystem
        durable.durable_unlink(pack)
    durable.fsync_dir(pack.parent)
