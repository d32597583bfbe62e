"""One recorder per store: the process that records into a store, and repairs it at start-up, holds an
exclusive lock on ROOT/recording.lock. Without it, `store recover` or a second recorder would take the
sequence being written (NAME.mcap.part) for one a crash tore, "recover" it and unlink it under the
writer. flock: the kernel drops the lock when its process dies, SIGKILL and power loss included, so a
crash never leaves a store locked.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from pathlib import Path

from ..errors import OutputError, Unavailable
from .catalog import OWNER_HINT

LOCK_NAME = "recording.lock"


class RecordingLock:
    def __init__(self, root: Path) -> None:
        self.path = root / LOCK_NAME
        self.fd: int | None = None

    def acquire(self) -> None:
        """Take the lock (held already: nothing to do), or raise Unavailable naming the process that holds it."""
        if self.fd is not None:
            return
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise OutputError(f"cannot open {self.path}: {e.strerror}", OWNER_HINT) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = _read_pid(fd)
            os.close(fd)
            if e.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            raise Unavailable(f"the store {self.path.parent} is in use by a running recorder (pid {holder}: the "
                              "daemon or `edge-omen record`)", "stop it first (`systemctl stop edge-omen`); "
                              "inspecting commands (store ls, du, show, verify) work beside it") from None
        with contextlib.suppress(OSError):  # for the message above, no state: never fsynced, and a full disk
            os.ftruncate(fd, 0)              # (which recording must survive) only leaves the holder unnamed
            os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd

    def release(self) -> None:
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.close(self.fd)  # closing the descriptor drops the flock
            self.fd = None


def _read_pid(fd: int) -> str:
    with contextlib.suppress(OSError, ValueError):
        return str(int(os.pread(fd, 32, 0).decode().strip()))
    return "unknown"
