"""The store's emergency space: a file it gives up when the disk is too full to record an eviction.

Evicting a sequence is journalled in the catalog (store.delete), and SQLite cannot commit a single
page on a disk with no free byte, so a disk that something else filled would keep the store from
freeing its own oldest drives. ROOT/reserve holds `store.reserve_bytes` of allocated blocks; retention
removes it when an eviction meets a full disk, evicts, and allocates it again once the disk has room.
It is no state: a missing or short one is simply made again.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from .. import durable

log = logging.getLogger("edge_omen.store")
RESERVE_NAME = "reserve"


def release(root: Path) -> bool:
    """Give the reserve's blocks back to the filesystem. False when there was none."""
    path = root / RESERVE_NAME
    try:
        size = path.stat().st_size
        removed = durable.durable_unlink(path)
    except OSError:
        return False
    if removed:
        log.warning("event=reserve_released bytes=%d (the disk is full: the catalog needs room to record "
                    "evictions)", size)
    return removed


def keep(root: Path, nbytes: int, free: int) -> None:
    """Allocate the reserve if it is missing or short, and only from a disk with room for it twice over,
    so that it is never what fills one."""
    path = root / RESERVE_NAME
    try:
        have = path.stat().st_size
    except FileNotFoundError:
        have = 0
    if nbytes <= 0 or have >= nbytes or free < 2 * (nbytes - have):
        return
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
        try:
            os.posix_fallocate(fd, 0, nbytes)  # blocks, not a sparse file: they must be there to give back
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as e:
        log.warning("event=reserve_not_made bytes=%d error=%s", nbytes, e.strerror)
        try:
            os.unlink(path)
        except OSError:
            pass
