"""Keep the store inside its bounds: a byte quota, and free-space watermarks with hysteresis.

Eviction starts when the store holds more than its quota, or the filesystem has less free space than
the low watermark; it deletes the oldest complete, unpinned sequences (from the catalog's index) until
the store is within its quota and, if free space was low, until the high watermark is free again. When
evicting every sequence it may would still not free the high watermark (something else filled the
disk), it frees only what the low one needs and keeps the rest: the newest drives stay, the oldest go one
by one as new ones come, instead of all of them for a mark that cannot be had back.
The quota bounds what the store holds (store.Usage): sequence files with their label sets, pack files,
and quarantine/. Pinned and open sequences are never evicted, and pack files go when their step ends,
not here: if these alone break a bound, an alarm is raised instead. Files set aside in quarantine/
(unreadable recordings, a damaged catalog) go first, oldest first: an unreadable file is worth less
than any drive. On a disk that something else filled to the last byte, the store's reserve
(reserve.py) gives the catalog room to record evictions.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from ..errors import DiskError
from . import reserve
from .store import Store, free_bytes

log = logging.getLogger("edge_omen.store")

BATCH = 64  # candidates fetched per catalog query


@dataclass
class EvictionReport:
    used_before: int
    free_before: int
    evicted: list[str] = field(default_factory=list)
    quarantine_dropped: list[str] = field(default_factory=list)
    freed_bytes: int = 0
    alarm: str | None = None

    @property
    def used_after(self) -> int:
        return self.used_before - self.freed_bytes


def enforce(store: Store) -> EvictionReport:
    """One retention pass. Cheap when nothing is to be done (three catalog sums, one statvfs, listings of
    quarantine/ and packs/)."""
    aside = store.quarantined()
    held = store.held(aside)
    used, packs = held.total, held.packs
    free = free_bytes(store.statvfs, store.root)
    report = EvictionReport(used_before=used, free_before=free)
    low_space = store.free_low_bytes > 0 and free < store.free_low_bytes
    want_free = store.free_high_bytes
    if low_space:  # the catalog's WAL first: its space costs no drive
        store.catalog.give_back_wal()
        free = free_bytes(store.statvfs, store.root)
        low_space = free < store.free_low_bytes
    low_only = low_space and free + store.catalog.evictable_bytes() + sum(n for _, _, n in aside) < want_free
    if low_only != store.low_mark_only:  # said when it starts and when it ends, not at every pass
        store.low_mark_only = low_only
        log.log(logging.WARNING if low_only else logging.INFO,
                "event=retention_low_mark_only on=%s free=%d high=%d (%s)", str(low_only).lower(), free,
                store.free_high_bytes, "other data fills the disk: evicting only what the low watermark "
                "needs" if low_only else "the high watermark is within reach again, or space is not low")
    if low_only:
        want_free = store.free_low_bytes

    def satisfied() -> bool:
        over_quota = used - report.freed_bytes > store.quota_bytes
        short = low_space and free + report.freed_bytes < want_free
        return not over_quota and not short

    def evict() -> None:
        while aside and not satisfied():
            _, path, n = aside.pop(0)
            store.drop_quarantined(path)
            report.freed_bytes += n
            report.quarantine_dropped.append(path.name)
            log.warning("event=quarantine_dropped file=%s bytes=%d (the store is over its bounds)", path.name, n)
        while not satisfied():
            batch = store.catalog.eviction_candidates(BATCH)
            if not batch:
                break
            for row in batch:
                if satisfied():
                    break
                report.freed_bytes += store.delete(row.id)
                report.evicted.append(row.id)

    try:
        evict()
    except DiskError:  # a disk too full for the catalog to journal a deletion: the reserve makes the room
        if not reserve.release(store.root):
            raise
        evict()
    if report.evicted:
        why = "over_quota" if used > store.quota_bytes else "low_space"
        log.info("event=retention_evicted n=%d freed=%d why=%s oldest=%s newest=%s", len(report.evicted),
                 report.freed_bytes, why, report.evicted[0], report.evicted[-1])
    if satisfied():
        store.catalog.clear_alarm("store_over_bounds")
    else:
        used_after = used - report.freed_bytes
        fixed = f"{store.catalog.pinned_bytes()} B of it pinned" + (f", {packs} B pack files" if packs else "")
        report.alarm = (f"nothing left to evict: store holds {used_after} B (quota {store.quota_bytes} B), {fixed}; "
                        f"{free + report.freed_bytes} B free (low watermark {store.free_low_bytes} B)")
        with store.catalog.transaction():
            store.catalog.raise_alarm("store_over_bounds", report.alarm, store.clock())
    reserve.keep(store.root, store.reserve_bytes, free_bytes(store.statvfs, store.root))
    return report
