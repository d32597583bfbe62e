"""The store's SQLite catalog: schema migrations, typed rows, and the queries the store needs.

SQLite in WAL mode with synchronous=FULL: a committed transaction survives a power cut, so the
catalog is the store's journal. Files on disk change only in the order the store's methods document.
"""

from __future__ import annotations

import contextlib
import functools
import json
import sqlite3
import threading
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Iterator
from urllib.parse import quote

from ..errors import BadInput, DiskError, OutputError, UnsupportedVersion

PIN_REASONS = ("replay", "pack", "validation", "job", "operator")
FINISHED_JOB_STATES = ("done", "failed", "cancelled")  # a job in one of them never runs again
_EVICTABLE = "state = 'complete' AND NOT EXISTS (SELECT 1 FROM pins p WHERE p.sequence_id = sequences.id)"
OWNER_HINT = ("run as the user that owns the store (the daemon's: `sudo -u edge-omen edge-omen ...`), or fix the "
              "owner and mode of the store's folder and its catalog files")
RECOVER_HINT = ("`edge-omen store recover` moves it to quarantine/ and rebuilds the catalog from the files, "
                "its pins, issuer versions, packs and finished jobs from catalog-mirror.json")


def _migrations() -> list[str]:
    folder = resources.files(__package__).joinpath("schema")
    return [folder.joinpath(n).read_text() for n in sorted(p.name for p in folder.iterdir() if p.name.endswith(".sql"))]


@functools.lru_cache(maxsize=4096)
def _names(text: str) -> tuple[str, ...]:
    """Camera and class lists repeat across rows: parse each distinct one once (store ls on 100k rows)."""
    return tuple(json.loads(text))


@functools.lru_cache(maxsize=4096)
def _counts(text: str) -> tuple[tuple[str, int], ...]:
    return tuple(json.loads(text).items())


@dataclass(frozen=True)
class SequenceRow:
    id: str
    file: str
    content_sha256: str | None
    bytes: int
    start_ns: int
    end_ns: int
    keyframes: int
    source: str
    cameras: tuple[str, ...]
    classes: dict[str, int]
    annotated_classes: tuple[str, ...]
    sim_version: str | None
    state: str
    integrity: str
    integrity_note: str | None
    added_ns: int

    @classmethod
    def from_sql(cls, r: sqlite3.Row) -> SequenceRow:
        d = dict(r)
        d["cameras"] = _names(d["cameras"])
        d["classes"] = dict(_counts(d["classes"]))
        d["annotated_classes"] = _names(d["annotated_classes"])
        return cls(**d)

    def to_sql(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["cameras"] = json.dumps(list(self.cameras))
        d["classes"] = json.dumps(self.classes, sort_keys=True)
        d["annotated_classes"] = json.dumps(list(self.annotated_classes))
        return d


@dataclass(frozen=True)
class Pin:
    sequence_id: str
    reason: str
    ref: str
    created_ns: int


@dataclass(frozen=True)
class LabelSetRow:
    sequence_id: str
    name: str
    version: int
    file: str
    producer: dict[str, Any]
    classes: tuple[str, ...]
    boxes: int
    created_ns: int
    bytes: int | None = None  # the file's size; None in a catalog from before schema 5 until reconciliation

    @classmethod
    def from_sql(cls, r: sqlite3.Row) -> LabelSetRow:
        d = dict(r)
        d["producer"] = json.loads(d["producer"])
        d["classes"] = tuple(json.loads(d["classes"]))
        return cls(**d)


def holds_schema(path: Path) -> bool:
    """Whether an existing catalog file is one (a `meta` table in SQLite), read without writing to it:
    an empty or foreign file must not be taken for an empty store and initialised over."""
    if path.stat().st_size == 0:
        return False
    try:
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as conn:
            return conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'meta'").fetchone() is not None
    except sqlite3.DatabaseError:
        return True  # not SQLite at all: opening it says so (unreadable)


def is_damage(e: sqlite3.Error) -> bool:
    """SQLite says the file itself is bad (not a busy lock, not an I/O error that may pass)."""
    return getattr(e, "sqlite_errorname", "").startswith(("SQLITE_CORRUPT", "SQLITE_NOTADB"))


def access_error(e: sqlite3.Error, path: object, read_only: bool = False) -> OutputError | None:
    """The catalog cannot be opened (as a writer, or at all): named, with the way out, or None when that
    is not the problem."""
    if not getattr(e, "sqlite_errorname", "").startswith(("SQLITE_READONLY", "SQLITE_CANTOPEN", "SQLITE_PERM")):
        return None
    what = f"store catalog {path}" if path else "the store catalog"
    return OutputError(f"cannot {'read' if read_only else 'write'} {what}: {e}", OWNER_HINT)


def damage(path: Path, thorough: bool = True) -> str | None:
    """What is wrong with an existing catalog file, or None. thorough: also SQLite's quick_check, which
    reads every page (0.3-0.4 s for 100,000 sequences here): for `store recover`, start-up and
    `store verify`, not for every command."""
    if path.stat().st_size == 0:
        return "is empty (0 bytes)"
    if not holds_schema(path):
        return "is an SQLite file without the store's tables"
    if not thorough:
        return None
    try:
        with contextlib.closing(sqlite3.connect(path, timeout=30.0)) as conn:
            found = [r[0] for r in conn.execute("PRAGMA quick_check")]
    except sqlite3.DatabaseError as e:
        if (denied := access_error(e, path)) is not None:
            raise denied from None
        if not is_damage(e):
            raise
        return f"is damaged ({e})"
    return None if found == ["ok"] else f"is damaged (quick_check: {'; '.join(found[:3])})"


class Catalog:
    """One SQLite connection per thread (the recorder's writer and the daemon's loop share a store):
    WAL lets them read side by side, and BEGIN IMMEDIATE makes a writer wait its turn.

    read_only: for inspection by a user who may read the store but not write it (the service's group):
    no migration (an older schema is refused), and a connection SQLite opens read-only, which reads the
    writer's WAL when one has the catalog open; with none (so no -wal file), SQLite could not make the
    -shm file it wants in a folder this user may not write, so the file is read as immutable, until a
    writer starts (its -wal file appears): the next query then reads through the WAL."""

    def __init__(self, path: Path, read_only: bool = False) -> None:
        self.path = path
        self.read_only = read_only
        self._local = threading.local()
        self._connections: list[sqlite3.Connection] = []
        self._lock = threading.Lock()
        try:
            self._check_schema() if read_only else self._migrate()
        except sqlite3.DatabaseError as e:
            if (denied := access_error(e, path, read_only) or disk_error(e, path)) is not None:
                raise denied from None
            if not is_damage(e) and "no such table" not in str(e):
                raise
            raise BadInput(f"store catalog {path} is unreadable: {e}", RECOVER_HINT) from None

    @property
    def db(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is not None and getattr(self._local, "immutable", False) and self._wal.exists():
            conn = None  # a writer started since: what it commits is in its WAL, which an immutable file skips
            # (the old connection stays open until close(): a cursor may still be reading from it)
        if conn is None:
            conn = self._connect_read_only() if self.read_only else self._connect()
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA foreign_keys=ON")
            self._local.conn = conn
            with self._lock:
                self._connections.append(conn)
        return conn

    @property
    def _wal(self) -> Path:
        return Path(f"{self.path}-wal")

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        return conn

    def _connect_read_only(self) -> sqlite3.Connection:
        uri = f"file:{quote(str(self.path))}?mode=ro"
        conn = sqlite3.connect(uri, uri=True, timeout=30.0, isolation_level=None, check_same_thread=False)
        self._local.immutable = False
        try:
            conn.execute("SELECT 1 FROM sqlite_master LIMIT 1")
            return conn
        except sqlite3.OperationalError:
            conn.close()
            if self._wal.exists():  # a writer has it open: its WAL must be read, not skipped
                raise
        self._local.immutable = True  # until a writer appears: `db` then opens it again, through the WAL
        return sqlite3.connect(uri + "&immutable=1", uri=True, isolation_level=None, check_same_thread=False)

    def _check_schema(self) -> None:
        have, want = self.schema_version, len(_migrations())
        if have > want:
            raise UnsupportedVersion(f"store catalog {self.path} has schema version {have}; this build "
                                     f"knows up to {want}", "upgrade edge-omen")
        if have < want:
            raise BadInput(f"store catalog {self.path} has schema version {have}, older than this build's {want}, "
                           "and is opened read-only", "the daemon upgrades it at its next start (or run the "
                           "command as the store's owner)")

    def _migrate(self) -> None:
        migrations = _migrations()
        self.db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        row = self.db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        version = int(row[0]) if row else 0
        if version > len(migrations):
            raise UnsupportedVersion(f"store catalog {self.path} has schema version {version}; this build "
                                     f"knows up to {len(migrations)}", "upgrade edge-omen")
        for v in range(version, len(migrations)):
            with self.transaction():
                for stmt in _statements(migrations[v]):
                    self.db.execute(stmt)
                self.db.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)", (str(v + 1),))

    @property
    def schema_version(self) -> int:
        return int(self.db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0])

    def transaction(self) -> _Tx:
        return _Tx(self.db, self.path)

    def give_back_wal(self) -> None:
        """Copy the WAL into the catalog file and truncate it, for a disk running out of space: SQLite
        lets the WAL grow to ~4 MB before reusing it, and never shrinks it on its own. Best effort: a
        reader holding an old snapshot, or a disk too full for the catalog file to grow, stops it."""
        with contextlib.suppress(sqlite3.OperationalError):
            self.db.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()

    def close(self) -> None:
        with self._lock:
            for conn in self._connections:
                conn.close()
            self._connections.clear()
        self._local = threading.local()

    # --- sequences -------------------------------------------------------------------------------

    def insert_sequence(self, row: SequenceRow) -> None:
        d = row.to_sql()
        cols = ", ".join(d)
        self.db.execute(f"INSERT INTO sequences ({cols}) VALUES ({', '.join('?' * len(d))})", list(d.values()))

    def update_sequence(self, sequence_id: str, **fields: Any) -> None:
        for k in ("cameras", "annotated_classes"):
            if k in fields:
                fields[k] = json.dumps(list(fields[k]))
        if "classes" in fields:
            fields["classes"] = json.dumps(fields["classes"], sort_keys=True)
        sets = ", ".join(f"{k} = ?" for k in fields)
        self.db.execute(f"UPDATE sequences SET {sets} WHERE id = ?", [*fields.values(), sequence_id])

    def delete_sequence_rows(self, sequence_id: str) -> int:
        """Returns how many pins went with it."""
        self.db.execute("DELETE FROM label_sets WHERE sequence_id = ?", (sequence_id,))
        pins = self.db.execute("DELETE FROM pins WHERE sequence_id = ?", (sequence_id,)).rowcount
        self.db.execute("DELETE FROM sequences WHERE id = ?", (sequence_id,))
        return pins

    def sequence(self, sequence_id: str) -> SequenceRow | None:
        r = self.db.execute("SELECT * FROM sequences WHERE id = ?", (sequence_id,)).fetchone()
        return None if r is None else SequenceRow.from_sql(r)

    def sequence_by_hash(self, sha256: str) -> SequenceRow | None:
        r = self.db.execute("SELECT * FROM sequences WHERE content_sha256 = ?", (sha256,)).fetchone()
        return None if r is None else SequenceRow.from_sql(r)

    def sequences(self, where: str = "1", params: tuple[Any, ...] = (), order: str = "start_ns, id",
                  limit: int | None = None) -> list[SequenceRow]:
        sql = f"SELECT * FROM sequences WHERE {where} ORDER BY {order}"
        if limit is not None:
            sql += f" LIMIT {int(limit)}"
        return [SequenceRow.from_sql(r) for r in self.db.execute(sql, params)]

    def eviction_candidates(self, limit: int) -> list[SequenceRow]:
        """Oldest complete, unpinned sequences first (walks the start_ns index, no directory scan)."""
        return self.sequences(_EVICTABLE, limit=limit)

    def evictable_bytes(self) -> int:
        """What evicting every candidate would free, their label sets included."""
        return self._bytes(_EVICTABLE)

    def total_bytes(self) -> int:
        """The sequence files' bytes (label sets: label_bytes)."""
        return int(self.db.execute("SELECT COALESCE(SUM(bytes), 0) FROM sequences WHERE state != 'deleting'"
                                   ).fetchone()[0])

    def label_bytes(self, sequence_id: str | None = None) -> int:
        """All label sets' bytes, or one sequence's."""
        if sequence_id is None:
            return int(self.db.execute("SELECT COALESCE(SUM(bytes), 0) FROM label_sets").fetchone()[0])
        return int(self.db.execute("SELECT COALESCE(SUM(bytes), 0) FROM label_sets WHERE sequence_id = ?",
                                   (sequence_id,)).fetchone()[0])

    def pinned_bytes(self) -> int:
        """Pinned sequences' bytes, their label sets included: what retention can never free."""
        return self._bytes("id IN (SELECT sequence_id FROM pins)")

    def _bytes(self, where: str, params: tuple[Any, ...] = ()) -> int:
        files = self.db.execute(f"SELECT COALESCE(SUM(bytes), 0) FROM sequences WHERE {where}", params).fetchone()[0]
        labels = self.db.execute("SELECT COALESCE(SUM(bytes), 0) FROM label_sets WHERE sequence_id IN "
                                 f"(SELECT id FROM sequences WHERE {where})", params).fetchone()[0]
        return int(files) + int(labels)

    def count(self) -> int:
        return int(self.db.execute("SELECT COUNT(*) FROM sequences").fetchone()[0])

    # --- pins ------------------------------------------------------------------------------------

    def add_pin(self, pin: Pin) -> None:
        self.db.execute("INSERT OR IGNORE INTO pins VALUES (?, ?, ?, ?)",
                        (pin.sequence_id, pin.reason, pin.ref, pin.created_ns))

    def remove_pins(self, sequence_id: str | None, reason: str | None, ref: str | None) -> int:
        where, params = _pin_match(sequence_id, reason, ref)
        return self.db.execute(f"DELETE FROM pins WHERE {where}", params).rowcount

    def pins(self, sequence_id: str | None = None, reason: str | None = None, ref: str | None = None) -> list[Pin]:
        where, params = _pin_match(sequence_id, reason, ref)
        return [Pin(**dict(r)) for r in self.db.execute(f"SELECT * FROM pins WHERE {where} ORDER BY created_ns",
                                                       params)]

    # --- label sets ------------------------------------------------------------------------------

    def insert_label_set(self, row: LabelSetRow) -> None:
        self.db.execute("INSERT INTO label_sets VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (row.sequence_id, row.name, row.version, row.file, json.dumps(row.producer, sort_keys=True),
                         json.dumps(list(row.classes)), row.boxes, row.created_ns, row.bytes))

    def label_sets(self, sequence_id: str | None = None, name: str | None = None) -> list[LabelSetRow]:
        clauses, params = [], []
        for col, val in (("sequence_id", sequence_id), ("name", name)):
            if val is not None:
                clauses.append(f"{col} = ?")
                params.append(val)
        where = " AND ".join(clauses) or "1"
        return [LabelSetRow.from_sql(r) for r in self.db.execute(
            f"SELECT * FROM label_sets WHERE {where} ORDER BY sequence_id, name, version", params)]

    def label_set_files(self) -> set[str]:
        return {r[0] for r in self.db.execute("SELECT file FROM label_sets")}

    # --- alarms ----------------------------------------------------------------------------------

    def raise_alarm(self, name: str, message: str, now_ns: int) -> None:
        self.db.execute("INSERT INTO alarms VALUES (?, ?, ?) ON CONFLICT (name) DO UPDATE SET message = excluded.message",
                        (name, message, now_ns))

    def clear_alarm(self, name: str) -> None:
        self.db.execute("DELETE FROM alarms WHERE name = ?", (name,))

    def alarms(self) -> dict[str, str]:
        return {r[0]: r[1] for r in self.db.execute("SELECT name, message FROM alarms ORDER BY name")}


class _Tx:
    """BEGIN IMMEDIATE ... COMMIT, or ROLLBACK on an exception (PowerCut included). A full disk or an I/O
    error, in the body or at COMMIT, is raised as the DiskError that callers already handle for files."""

    def __init__(self, db: sqlite3.Connection, path: Path) -> None:
        self.db = db
        self.path = path

    def __enter__(self) -> sqlite3.Connection:
        try:
            self.db.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as e:
            raise disk_error(e, self.path) or e
        return self.db

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: object) -> None:
        try:
            if et is None:
                self.db.execute("COMMIT")
            elif self.db.in_transaction:  # SQLite has already rolled back after a full disk or an I/O error
                self.db.execute("ROLLBACK")
        except sqlite3.OperationalError as failed:
            if self.db.in_transaction:  # a COMMIT that failed leaves the transaction open: end it
                self.db.execute("ROLLBACK")
            raise disk_error(failed, self.path) or failed
        if isinstance(e, sqlite3.OperationalError) and (named := disk_error(e, self.path)) is not None:
            raise named from e


def disk_error(e: sqlite3.Error, path: Path) -> DiskError | None:
    """SQLite's full disk or I/O error as DiskError, or None when it is something else."""
    name = getattr(e, "sqlite_errorname", "")
    if name == "SQLITE_FULL":
        return DiskError(f"disk full while writing the store catalog {path}",
                         "free space on that disk; the store's retention frees only its own unpinned sequences")
    if name.startswith("SQLITE_IOERR"):
        return DiskError(f"I/O error writing the store catalog {path}: {e}")
    return None


def _pin_match(sequence_id: str | None, reason: str | None, ref: str | None) -> tuple[str, list[str]]:
    """The WHERE clause for pins matching every given field (None: any)."""
    given = [(col, v) for col, v in (("sequence_id", sequence_id), ("reason", reason), ("ref", ref)) if v is not None]
    return " AND ".join(f"{col} = ?" for col, _ in given) or "1", [v for _, v in given]


def _statements(script: str) -> Iterator[str]:
    lines = [ln.split("--", 1)[0] for ln in script.splitlines()]
    for stmt in "\n".join(lines).split(";"):
        if stmt.strip():
            yield stmt.strip()
