"""Durable file writes: the one place where edge-omen creates, fsyncs, renames and deletes files.

Every piece of state on disk (sequence files, catalog side files, label sets, manifests, pointers) is
written through these functions, so a crash or power cut leaves either the old file or the new one,
never half of either. Keeping them in one module also gives tests one seam to simulate the disk:
`simulate(Faults(...))` makes a power cut drop what was not yet durable, or a write fail with ENOSPC.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterator

from .errors import DiskError, OutputError

TEMP_SUFFIX = ".tmp"


class PowerCut(BaseException):
    """Raised by the simulated disk at the moment power is lost (a BaseException: nothing may catch it)."""


@dataclass
class Faults:
    """A simulated disk. A power cut keeps only what a real one would: data fsynced, and directory
    entries (creates, renames, deletes) whose directory was fsynced afterwards.

    `cut_at_op`: raise PowerCut at the N-th durable operation (1-based), counted in `ops`.
    `enospc_after_bytes`: writes beyond this many bytes (through this layer) fail with ENOSPC.
    """

    cut_at_op: int | None = None
    enospc_after_bytes: int | None = None
    ops: int = 0
    bytes_written: int = 0
    _synced_len: dict[tuple[int, int], int] = field(default_factory=dict)  # (dev, inode) -> durable length
    _paths: dict[tuple[int, int], str] = field(default_factory=dict)  # (dev, inode) -> current path
    _pending: dict[str, list[tuple[Any, ...]]] = field(default_factory=dict)  # dir -> undo log
    _backups: int = 0

    def op(self, what: str) -> None:
        self.ops += 1
        if self.cut_at_op is not None and self.ops >= self.cut_at_op:
            raise PowerCut(f"power cut at operation {self.ops} ({what})")

    def _key(self, path: str | os.PathLike[str]) -> tuple[int, int]:
        st = os.lstat(path)
        return (st.st_dev, st.st_ino)

    def _backup(self, path: str) -> str:
        self._backups += 1
        backup = f"{path}.powercut-backup-{self._backups}"
        os.link(path, backup, follow_symlinks=False)
        return backup

    def after_create(self, path: str) -> None:
        key = self._key(path)
        self._synced_len[key] = 0
        self._paths[key] = path
        self._pending.setdefault(os.path.dirname(path), []).append(("create", path))

    def after_fsync(self, f: IO[Any]) -> None:
        st = os.fstat(f.fileno())
        self._synced_len[(st.st_dev, st.st_ino)] = st.st_size

    def before_replace(self, src: str, dst: str) -> tuple[Any, ...]:
        return ("replace", src, dst, self._backup(dst) if os.path.lexists(dst) else None)

    def after_replace(self, entry: tuple[Any, ...]) -> None:
        _, src, dst, _ = entry
        key = self._key(dst)
        if key in self._paths:
            self._paths[key] = dst
        self._pending.setdefault(os.path.dirname(dst), []).append(entry)

    def before_unlink(self, path: str) -> None:
        self._pending.setdefault(os.path.dirname(path), []).append(("unlink", path, self._backup(path)))

    def after_mkdir(self, path: str) -> None:
        self._pending.setdefault(os.path.dirname(path), []).append(("mkdir", path))

    def after_fsync_dir(self, path: str) -> None:
        for entry in self._pending.pop(path.rstrip("/") or "/", []):
            if entry[0] in ("replace", "unlink") and entry[-1]:
                os.unlink(entry[-1])  # the old file is gone for good now

    def cut(self) -> None:
        """Put the disk in the state a power loss would leave: undo non-durable directory changes,
        then drop file data that was not fsynced."""
        for directory in list(self._pending):
            for entry in reversed(self._pending.pop(directory)):
                kind = entry[0]
                if kind == "create":
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(entry[1])
                elif kind == "replace":
                    _, src, dst, backup = entry
                    with contextlib.suppress(FileNotFoundError):
                        os.replace(dst, src)
                        self._paths.update({k: src for k, p in self._paths.items() if p == dst})
                    if backup:
                        os.replace(backup, dst)
                elif kind == "unlink":
                    _, path, backup = entry
                    os.replace(backup, path)
                elif kind == "mkdir":
                    import shutil

                    shutil.rmtree(entry[1], ignore_errors=True)
        for key, length in self._synced_len.items():
            path = self._paths.get(key)
            if not path or not os.path.lexists(path):
                continue
            st = os.lstat(path)
            if stat.S_ISREG(st.st_mode) and (st.st_dev, st.st_ino) == key and st.st_size > length:
                os.truncate(path, length)


_faults: Faults | None = None


@contextlib.contextmanager
def simulate(faults: Faults) -> Iterator[Faults]:
    """Route every durable operation through a simulated disk (tests only)."""
    global _faults
    previous, _faults = _faults, faults
    try:
        yield faults
    finally:
        _faults = previous


class _SimFile:
    """A file opened through the simulated disk: counts writes, can fail them with ENOSPC."""

    def __init__(self, f: IO[bytes], faults: Faults) -> None:
        self._f = f
        self._faults = faults

    def write(self, data: bytes) -> int:
        fl = self._faults
        fl.op("write")
        if fl.enospc_after_bytes is not None and fl.bytes_written + len(data) > fl.enospc_after_bytes:
            room = max(0, fl.enospc_after_bytes - fl.bytes_written)
            if room:
                self._f.write(data[:room])  # a real full disk takes what fits, then fails
                fl.bytes_written += room
            raise OSError(errno.ENOSPC, "No space left on device (simulated)")
        fl.bytes_written += len(data)
        return self._f.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)

    def __enter__(self) -> _SimFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self._f.close()


# --- the operations ---------------------------------------------------------------------------------


def create_file(path: str | os.PathLike[str], mode: int = 0o644, *,
                named: str | os.PathLike[str] | None = None) -> IO[bytes]:
    """Create (or truncate) a file for writing; it is durable once fsynced and its directory fsynced.
    named: the file the user asked for, when `path` is its temporary name (an error names that one)."""
    path = os.path.abspath(path)
    if _faults is not None:
        _faults.op("create")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    except OSError as e:
        raise os_error(e, named or path) from e
    f = os.fdopen(fd, "wb")
    if _faults is None:
        return f
    _faults.after_create(path)
    return _SimFile(f, _faults)  # type: ignore[return-value]


def fsync_file(f: IO[Any]) -> None:
    """Flush Python's buffer and the kernel's page cache for an open file."""
    f.flush()
    if _faults is not None:
        _faults.op("fsync")
    os.fsync(f.fileno())
    if _faults is not None:
        _faults.after_fsync(f)


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Make creates, renames and unlinks inside `path` survive power loss."""
    path = os.fspath(path)
    if _faults is not None:
        _faults.op("fsync_dir")
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    if _faults is not None:
        _faults.after_fsync_dir(os.path.abspath(path))


def durable_replace(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Rename `src` over `dst` and fsync the directory that holds `dst`."""
    src, dst = os.path.abspath(src), os.path.abspath(dst)
    entry = None
    if _faults is not None:
        _faults.op("replace")
        entry = _faults.before_replace(src, dst)
    os.replace(src, dst)
    if _faults is not None and entry is not None:
        _faults.after_replace(entry)
    fsync_dir(os.path.dirname(dst))


def durable_symlink(target: str | os.PathLike[str], link: str | os.PathLike[str]) -> None:
    """Point `link` at `target` atomically (a new symlink renamed over the old one)."""
    link = os.path.abspath(link)
    tmp = os.path.join(os.path.dirname(link), f".{os.path.basename(link)}.{os.getpid()}{TEMP_SUFFIX}")
    if _faults is not None:
        _faults.op("symlink")
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)
    os.symlink(target, tmp)
    if _faults is not None:
        _faults._pending.setdefault(os.path.dirname(tmp), []).append(("create", tmp))
    durable_replace(tmp, link)


def durable_unlink(path: str | os.PathLike[str]) -> bool:
    """Remove a file and make the removal durable. Returns False if it was already gone."""
    path = os.path.abspath(path)
    if not os.path.lexists(path):
        return False
    if _faults is not None:
        _faults.op("unlink")
        _faults.before_unlink(path)
    os.unlink(path)
    fsync_dir(os.path.dirname(path))
    return True


def make_dirs(path: str | os.PathLike[str]) -> Path:
    """Create a directory (and parents) durably; an existing one is fine."""
    path = Path(os.path.abspath(path))
    missing = []
    p = path
    while not p.exists():
        missing.append(p)
        p = p.parent
    if not p.is_dir():
        raise OutputError(f"{path} is a file, not a folder" if p == path else
                          f"cannot create the folder {path}: {p} is a file, not a folder",
                          "name a folder (new or existing) there instead")
    for d in reversed(missing):
        if _faults is not None:
            _faults.op("mkdir")
        try:
            d.mkdir()
        except FileExistsError:
            continue
        except OSError as e:
            raise os_error(e, d) from e
        if _faults is not None:
            _faults.after_mkdir(str(d))
        fsync_dir(d.parent)
    return path


def atomic_write(path: str | os.PathLike[str], data: bytes | str, mode: int = 0o644) -> None:
    """Replace `path` with `data` atomically: temp file in the same directory, fsync, rename, fsync dir."""
    path = Path(path)
    if isinstance(data, str):
        data = data.encode()
    tmp = path.with_name(f".{path.name}.{os.getpid()}{TEMP_SUFFIX}")
    try:
        with create_file(tmp, mode, named=path) as f:
            f.write(data)
            fsync_file(f)
        durable_replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise os_error(e, path) from e


def atomic_copy(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Copy `src` to `dst` whole or not at all (as atomic_write); a failed write names `dst`, not `src`."""
    dst = Path(dst)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}{TEMP_SUFFIX}")
    with open(src, "rb") as fin:
        try:
            with create_file(tmp, named=dst) as out:
                shutil.copyfileobj(fin, out, 1 << 20)
                fsync_file(out)
            durable_replace(tmp, dst)
        except BaseException as e:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            if isinstance(e, OSError):
                raise os_error(e, dst) from e
            raise


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    atomic_write(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def check_target(path: str | os.PathLike[str]) -> None:
    """Refuse, before any work, an output file that cannot be written: a directory, or one whose folder
    is missing (an hour of inference should not end in 'cannot write')."""
    p = Path(path)
    if p.is_dir() or not p.parent.is_dir():  # the errors writing it would give, named as os_error names them
        code = errno.EISDIR if p.is_dir() else errno.ENOENT
        raise os_error(OSError(code, os.strerror(code)), p)


def check_folder(path: str | os.PathLike[str]) -> Path:
    """Make an output folder now and create (then remove) a file in it, so a folder that cannot take
    files is refused before the work whose results would go there, not after it."""
    folder = make_dirs(path)
    probe = folder / f".edge-omen-probe-{os.getpid()}"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except FileExistsError:
        pass
    except OSError as e:
        raise os_error(e, folder) from None
    probe.unlink(missing_ok=True)
    return folder


def os_error(e: OSError, path: object, full_hint: str = "free space on that disk, or write elsewhere"
             ) -> DiskError | OutputError:
    """Name an OSError from writing `path` as the edge-omen error a user can act on."""
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        return DiskError(f"disk full while writing {path}", full_hint)
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError(f"cannot write {path}: {e.strerror}", "check permissions and mount")
    if e.errno in (errno.ENOENT, errno.ENOTDIR):
        parent = Path(str(path)).parent
        if e.errno == errno.ENOENT and parent.is_dir():  # /proc, /sys: the folder is there, new files are not allowed
            return OutputError(f"cannot write {path}: {parent} does not allow new files", "write elsewhere")
        return OutputError(f"cannot write {path}: its directory does not exist", "create it first")
    if e.errno == errno.ENAMETOOLONG:
        return OutputError(f"cannot write {path}: {e.strerror}", "use a shorter name (255 bytes per name at most)")
    if e.errno == errno.EISDIR:
        return OutputError(f"cannot write {path}: it is a directory", "name a file, e.g. one inside that directory")
    return DiskError(f"I/O error writing {path}: {e.strerror}")
