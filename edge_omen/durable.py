"""Durable file writes: the one place where edge-omen fsyncs and renames.

Every piece of state on disk (sequence files, catalog side files, manifests, pointers) is written
through these functions, so a crash or power cut leaves either the old file or the new one, never
half of either. Keeping them in one module also gives tests a single seam to simulate power loss.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from typing import IO, Any

from .errors import DiskError, OutputError

TEMP_SUFFIX = ".tmp"


def fsync_file(f: IO[Any]) -> None:
    """Flush Python's buffer and the kernel's page cache for an open file."""
    f.flush()
    os.fsync(f.fileno())


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Make a rename or unlink inside `path` survive power loss."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def durable_replace(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Rename `src` over `dst` and fsync the directory that holds `dst`."""
    os.replace(src, dst)
    fsync_dir(Path(dst).parent)


def durable_unlink(path: str | os.PathLike[str]) -> None:
    """Remove a file and make the removal durable; a file already gone is fine."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        return
    fsync_dir(Path(path).parent)


def atomic_write(path: str | os.PathLike[str], data: bytes | str, mode: int = 0o644) -> None:
    """Replace `path` with `data` atomically: temp file in the same directory, fsync, rename, fsync dir."""
    path = Path(path)
    if isinstance(data, str):
        data = data.encode()
    tmp = path.with_name(f".{path.name}.{os.getpid()}{TEMP_SUFFIX}")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            fsync_file(f)
        durable_replace(tmp, path)
    except OSError as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise os_error(e, path) from e


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    atomic_write(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def os_error(e: OSError, path: object) -> DiskError | OutputError:
    """Name an OSError from writing `path` as the edge-omen error a user can act on."""
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        return DiskError(f"disk full while writing {path}", "free space or lower the store quota")
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError(f"cannot write {path}: {e.strerror}", "check permissions and mount")
    if e.errno in (errno.ENOENT, errno.ENOTDIR):
        return OutputError(f"cannot write {path}: its directory does not exist", "create it first")
    return DiskError(f"I/O error writing {path}: {e.strerror}")
