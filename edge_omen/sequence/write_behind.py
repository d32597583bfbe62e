"""A file whose writes, SHA-256 and fsyncs happen on a thread of its own.

The recorder's writer thread is its bottleneck: per message it encodes, indexes and chunks in Python,
and per byte it hashed, copied into the kernel and waited for fsync. hashlib and file writes release
the GIL, so done here, on the second core, they overlap the encoding of what comes next instead of
following it. `hand_off()` starts making everything written so far durable and waits only for the
hand-off before it, so one fsync overlaps the next stretch of encoding; `sync()` waits for all of it.
A failure (a full disk, a simulated power cut) is raised in the caller's thread at its next call. The
bytes waiting are bounded, so a slow disk slows the caller (whose camera queue then fills and drops
frames first) instead of growing memory.
"""

from __future__ import annotations

import hashlib
import threading
from collections import deque
from typing import IO

from .. import durable

MAX_PENDING_BYTES = 32 * 1024 * 1024
_SYNC = object()
_CLOSE = object()


class WriteBehindFile:
    """Write-only, append-only: what `mcap.writer.Writer` needs (write, tell, flush), plus `hand_off`,
    `sync` and `close`. Bytes handed to `write` must not change afterwards (mcap hands over finished records)."""

    def __init__(self, f: IO[bytes], max_pending_bytes: int = MAX_PENDING_BYTES) -> None:
        self._f = f
        self._limit = max_pending_bytes
        self.sha256 = hashlib.sha256()
        self._pos = 0
        self._items: deque[tuple[object, int]] = deque()  # (bytes or a marker, its length)
        self._pending = 0  # bytes handed over, not yet written
        self._queued = 0  # items handed over, ever
        self._done = 0  # items finished by the thread, ever
        self._last_hand_off = 0  # the ticket of the last hand-off's fsync
        self._failure: BaseException | None = None
        self._closed = False
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="write-behind", daemon=True)
        self._thread.start()

    # --- the caller's side ---------------------------------------------------------------------------

    def write(self, data: bytes) -> int:
        n = len(data)
        with self._cv:
            self._cv.wait_for(lambda: self._pending < self._limit or self._failure is not None)
            self._check()
            self._hand_over(data, n)
        self._pos += n
        return n

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Only reports a failure so far: durability is `sync`'s job."""
        with self._cv:
            self._check()

    def hand_off(self) -> None:
        """Start making everything written so far durable; return once the previous hand-off is."""
        with self._cv:
            self._check()
            previous, self._last_hand_off = self._last_hand_off, self._hand_over(_SYNC, 0)
            self._wait(previous)
            self._check()

    def sync(self) -> None:
        """Return once everything written so far is on disk (written and fsynced)."""
        with self._cv:
            self._check()
            self._wait(self._hand_over(_SYNC, 0))
            self._check()

    def close(self) -> None:
        """Write what is pending (no fsync), end the thread and close the file. A failure is not raised
        here: `sync` raises it, and a writer that met one only closes to let go."""
        try:
            with self._cv:
                if self._thread.is_alive() and not self._closed:  # not after a failure, nor a second close
                    self._wait(self._hand_over(_CLOSE, 0))
                self._closed = True  # the thread is gone: a later write or sync would wait for it forever
            self._thread.join()
        finally:
            self._f.close()

    def _hand_over(self, item: object, n: int) -> int:
        """Queue `item` (the caller holds the lock); returns its ticket."""
        self._items.append((item, n))
        self._pending += n
        self._queued += 1
        self._cv.notify_all()
        return self._queued

    def _wait(self, ticket: int) -> None:
        """Until the thread has finished item `ticket`, or failed (the caller holds the lock)."""
        self._cv.wait_for(lambda: self._done >= ticket or self._failure is not None)

    def _check(self) -> None:
        if self._failure is not None:
            raise self._failure
        if self._closed:
            raise ValueError("I/O operation on a closed write-behind file")

    # --- the thread's side ---------------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: bool(self._items))
                item, n = self._items.popleft()
            try:
                if item is _SYNC:
                    durable.fsync_file(self._f)
                elif item is not _CLOSE:
                    self.sha256.update(item)  # type: ignore[arg-type]
                    self._f.write(item)  # type: ignore[arg-type]
            except BaseException as e:  # handed to the caller: OSError, or the simulated disk's PowerCut
                with self._cv:
                    self._failure = e
                    self._cv.notify_all()
                return
            with self._cv:
                self._pending -= n
                self._done += 1
                self._cv.notify_all()
            if item is _CLOSE:
                return
