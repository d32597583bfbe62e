"""The root error and its named kinds, each with the exit code the CLI returns for it.

Libraries raise these; only the CLI (and later the daemon's loop boundary) catches them. Every error
carries a message naming the problem and, where there is one, a hint saying what to do.
Exit codes follow BSD sysexits where one fits, so a supervisor can tell them apart.
"""

from __future__ import annotations

import errno
import os

EXIT_OK = 0
EXIT_INTERNAL = 1  # a bug: the CLI prints a traceback only for this
EXIT_USAGE = 2  # argparse's own code for bad flags
EXIT_BAD_INPUT = 65  # EX_DATAERR: corrupt, truncated or unsupported input
EXIT_NO_INPUT = 66  # EX_NOINPUT: a named input does not exist
EXIT_UNAVAILABLE = 69  # EX_UNAVAILABLE: a needed service or component is missing
EXIT_CANT_CREATE = 73  # EX_CANTCREAT: an output cannot be written
EXIT_IO = 74  # EX_IOERR: the disk failed us (full disk, I/O error)
EXIT_INTERRUPTED = 75  # EX_TEMPFAIL: stopped on request; state saved, run again to resume
EXIT_VERIFICATION = 77  # EX_NOPERM: a signature, hash or gate check failed
EXIT_CONFIG = 78  # EX_CONFIG: the configuration is invalid
EXIT_RESOURCE = 79  # a resource limit (memory budget, byte quota) cannot be met

EXIT_CODES: dict[int, str] = {
    EXIT_OK: "success",
    EXIT_INTERNAL: "internal error (a bug: please report it with the traceback)",
    EXIT_USAGE: "usage error (bad flags or arguments)",
    EXIT_BAD_INPUT: "bad input: corrupt, truncated or unsupported file or value",
    EXIT_NO_INPUT: "a named input file or directory does not exist",
    EXIT_UNAVAILABLE: "a needed service or component is unavailable, or busy (a store another recorder holds)",
    EXIT_CANT_CREATE: "an output cannot be created",
    EXIT_IO: "I/O error (disk full, read or write failure)",
    EXIT_INTERRUPTED: "interrupted on request; progress saved, run again to resume",
    EXIT_VERIFICATION: "verification failed (signature, hash or gate)",
    EXIT_CONFIG: "invalid configuration",
    EXIT_RESOURCE: "a resource limit cannot be met (memory budget, quota)",
}


class EdgeOmenError(Exception):
    """Root of every error edge-omen raises on purpose."""

    exit_code = EXIT_INTERNAL

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return f"{self.message} ({self.hint})" if self.hint else self.message


class UsageError(EdgeOmenError):
    exit_code = EXIT_USAGE


class ConfigError(EdgeOmenError):
    exit_code = EXIT_CONFIG


class InputMissing(EdgeOmenError):
    exit_code = EXIT_NO_INPUT

    def __init__(self, path: object, what: str = "file", hint: str = "check the path") -> None:
        super().__init__(f"{what} not found: {path}", hint)


class BadInput(EdgeOmenError):
    exit_code = EXIT_BAD_INPUT


class UnsupportedVersion(BadInput):
    """Written by a newer (or unknown) format than this build reads."""


class TruncatedInput(BadInput):
    """A file ends before its last record: a torn write (power loss, crash)."""


class Unavailable(EdgeOmenError):
    exit_code = EXIT_UNAVAILABLE


class OutputError(EdgeOmenError):
    exit_code = EXIT_CANT_CREATE


class DiskError(EdgeOmenError):
    exit_code = EXIT_IO


class Interrupted(EdgeOmenError):
    exit_code = EXIT_INTERRUPTED


class VerificationError(EdgeOmenError):
    exit_code = EXIT_VERIFICATION


class ResourceLimit(EdgeOmenError):
    exit_code = EXIT_RESOURCE


def require_file(path: str | os.PathLike[str], what: str) -> None:
    """An input that must be a readable regular file: missing is InputMissing, a directory (or other)
    or one this user may not read BadInput."""
    p = os.fspath(path)
    if not os.path.exists(p):
        raise InputMissing(path, what)
    if not os.path.isfile(p):  # a device or a FIFO would be read without end, or block
        kind = "a directory" if os.path.isdir(p) else "not a regular file (a device, pipe or socket)"
        article = "an" if what[:1].lower() in "aeiou" or what.startswith("ONNX") else "a"
        raise BadInput(f"{path} is {kind}, not {article} {what} file", "name the file itself")
    try:
        with open(p, "rb"):
            pass
    except OSError as e:
        raise unreadable(e, path, what) from None


def unreadable(e: OSError, path: object, what: str) -> BadInput:
    """An input that exists but cannot be read, named with the way out."""
    hint = "check its owner and mode" if e.errno in (errno.EACCES, errno.EPERM) else None
    return BadInput(f"cannot read {what} {path}: {e.strerror}", hint)
