"""The bounded store: sequence files plus their catalog, pins and label sets, kept consistent.

Layout under the root:
    catalog.sqlite            the catalog (WAL)
    catalog-mirror.json       its pins, issuer versions, packs and finished jobs, which the files cannot give back
    recording.lock            held by the one process that records into the store (lock.py)
    reserve                   space given up when a full disk blocks an eviction (reserve.py)
    sequences/<id>.mcap       finished sequences (<id>.mcap.part while recording)
    labels/<id>/<name>.v<N>.json  label sets
    quarantine/               files that could not be read, each with a .reason.txt
    packs/<pack id>/          an accepted pack's model, segmenter, masks (packs/files.py)

Order of operations (what keeps a crash harmless, see reconcile.py for the other half):
- recording: catalog row 'open' first, then the file; the row becomes 'complete' after the rename;
- deleting: row marked 'deleting' first, then the files go, then the rows;
- label sets and ingested files: the file is made durable first, then catalogued.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .. import durable
from ..errors import BadInput, InputMissing, OutputError, ResourceLimit
from ..sequence import format as fmt
from ..sequence.info import sequence_info
from . import mirror, reserve
from .catalog import PIN_REASONS, RECOVER_HINT, Catalog, LabelSetRow, Pin, SequenceRow, damage
from .labels import LabelSet, read_label_set, to_json, validate
from .lock import RecordingLock

if TYPE_CHECKING:
    from ..config import Config

log = logging.getLogger("edge_omen.store")
CATALOG_NAME = "catalog.sqlite"
HASH_CHUNK_BYTES = 1024 * 1024
REASON_SUFFIX = ".reason.txt"  # beside each file in quarantine/: why it is there


class PinRefused(ResourceLimit):
    """Pinning would make pinned data exceed the quota: refused rather than ever evicting a pin."""


@dataclass(frozen=True)
class Usage:
    """What the store holds. The quota bounds `held_bytes`: the sequence files, their label sets, the
    files of accepted packs and what quarantine/ holds. The catalog, its WAL and mirror and the reserve
    (`bookkeeping_bytes`) are outside it, bounded by the number of sequences and by store.reserve_bytes;
    the free-space watermarks cover the whole disk."""
    sequences: int
    bytes: int  # the sequence files
    pinned_bytes: int  # pinned sequences and their label sets
    quota_bytes: int
    free_bytes: int
    alarms: dict[str, str]
    quarantine_bytes: int = 0  # files set aside (quarantine/): within the quota, the first to go
    label_bytes: int = 0
    pack_bytes: int = 0  # packs/: models, segmenters and masks that accepted packs brought
    held_bytes: int = 0
    bookkeeping_bytes: int = 0


@dataclass(frozen=True)
class Held:
    """What the quota counts, by part (Store.held): the one sum retention and `store du` both report."""
    files: int  # the sequence files
    labels: int  # their label sets
    quarantine: int  # quarantine/
    packs: int  # packs/

    @property
    def total(self) -> int:
        return self.files + self.labels + self.quarantine + self.packs


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(HASH_CHUNK_BYTES):
            h.update(chunk)
    return h.hexdigest()


def folder_bytes(path: Path) -> int:
    """Bytes of the files under `path` (0 if it is not there); a file that goes meanwhile is skipped."""
    total = 0
    for dirpath, _, names in os.walk(path):
        for n in names:
            try:
                total += os.lstat(os.path.join(dirpath, n)).st_size
            except OSError:
                pass
    return total


def free_bytes(statvfs: Callable[[str], os.statvfs_result], root: Path) -> int:
    st = statvfs(str(root))
    return st.f_bavail * st.f_frsize


class Store:
    def __init__(self, root: str | os.PathLike[str], *, quota_bytes: int, free_low_bytes: int = 0,
                 free_high_bytes: int = 0, statvfs: Callable[[str], os.statvfs_result] = os.statvfs,
                 clock: Callable[[], int] = time.time_ns, rebuild_damaged_catalog: bool = False,
                 read_only: bool = False, reserve_bytes: int = 0) -> None:
        """rebuild_damaged_catalog: a catalog file that holds no catalog (empty, another SQLite file) or
        fails SQLite's quick_check is moved into quarantine/ and a new one started, for reconciliation to
        fill from the files and the mirror (`store recover`, and the daemon's and recorder's start-up,
        which therefore take the recording lock first); without it, an empty or foreign catalog is refused
        when sequences or labels are beside it. read_only: an existing store, for inspection by a user who
        may read it but not write it; nothing is created, repaired or restored, and a write is refused."""
        self.read_only = read_only
        folder = Path if read_only else durable.make_dirs
        self.root = folder(root)
        self.sequences_dir = folder(self.root / "sequences")
        self.labels_dir = folder(self.root / "labels")
        self.quarantine_dir = folder(self.root / "quarantine")
        self.packs_dir = self.root / "packs"  # made by the first pack ingested (packs/files.py)
        self.quota_bytes = quota_bytes
        self.free_low_bytes = free_low_bytes
        self.free_high_bytes = max(free_high_bytes, free_low_bytes)
        self.reserve_bytes = reserve_bytes  # kept by retention (reserve.py)
        self.low_mark_only = False  # retention's last low-space pass could free only the low watermark
        self.statvfs = statvfs
        self.clock = clock
        self.catalog_moved_aside: dict[str, str] | None = None  # {"file", "reason"} when rebuilt
        self.recording_lock = RecordingLock(self.root)
        if rebuild_damaged_catalog:  # only the process that records and repairs may move a catalog aside
            self.recording_lock.acquire()
        try:
            self._check_catalog(self.root / CATALOG_NAME, rebuild_damaged_catalog)
            self.catalog = Catalog(self.root / CATALOG_NAME, read_only=read_only)
        except BaseException:
            self.recording_lock.release()
            raise
        self.issuers_restored: tuple[str, ...] = ()
        self.packs_restored: tuple[str, ...] = ()
        self.mirror_quarantined: str | None = None  # why an unreadable mirror was moved aside at open
        if not read_only:
            self._begin_restore()

    def _begin_restore(self) -> None:
        try:
            m = mirror.begin_restore(self.catalog)
        except BadInput as e:
            self.quarantine_mirror(str(e))
            return
        self.issuers_restored = tuple(sorted(m.issuers)) if m else ()
        self.packs_restored = tuple(str(r[0]) for r in m.packs) if m else ()

    def quarantine_mirror(self, reason: str) -> None:
        self.quarantine(self.root / mirror.MIRROR_NAME, reason)
        mirror.give_up(self.catalog)
        self.mirror_quarantined = reason
        log.error("event=catalog_mirror_unreadable problem=%r", reason)

    def write_mirror(self) -> None:
        """Called after pins, issuer versions, packs or finished jobs change (mirror.py says why)."""
        mirror.write(self.catalog)

    def _check_catalog(self, path: Path, rebuild: bool) -> None:
        if path.exists() and not path.is_file():
            raise BadInput(f"store catalog {path} is not a file", "rename or remove what is there; `edge-omen store "
                           f"--root {self.root} recover` then rebuilds the catalog from the sequence files")
        if not path.exists() or (what := damage(path, thorough=rebuild)) is None:
            return
        files = sum(1 for _ in self.sequences_dir.glob("*.mcap"))
        labels = any(p.is_file() for p in self.labels_dir.rglob("*"))
        # with nothing beside it (a crash as the store was made) a writer starts anew
        if not rebuild and (files or labels or self.read_only):
            raise BadInput(f"store catalog {path} {what}, beside {files} sequence files: it is not taken for "
                           "an empty store",
                           RECOVER_HINT.replace("store recover", f"store --root {self.root} recover"))
        aside = self.quarantine_dir / f"{CATALOG_NAME}.damaged-{self.clock()}"
        for suffix in ("", "-wal", "-shm"):
            if Path(f"{path}{suffix}").exists():
                os.replace(f"{path}{suffix}", f"{aside}{suffix}")
        durable.fsync_dir(self.root)
        self.catalog_moved_aside = {"file": aside.name, "reason": f"catalog {what}"}
        log.error("event=catalog_damaged path=%s problem=%r moved_to=%s sequence_files=%d", path, what, aside, files)

    @classmethod
    def from_config(cls, cfg: Config, *, root: Path | None = None, must_exist: bool = False,
                    **kw: object) -> Store:
        """The configured store (or the one at `root`). must_exist: refuse to create one (inspection
        commands: a mistyped path is an error, not a new empty store)."""
        s = cfg.store
        root = (root or s.root).expanduser()
        must_exist = must_exist or bool(kw.get("read_only"))
        if must_exist and not (root / CATALOG_NAME).exists():
            raise InputMissing(root, "store", "set store.root, or pass --root to the store commands; the daemon "
                               "creates it on its first start and `edge-omen store recover` makes an empty one")
        if root.exists() and not root.is_dir():
            raise OutputError(f"store root {root} is a file, not a folder", "set store.root (or --root) to a folder")
        if root.is_dir() and not (root / CATALOG_NAME).exists() and not (root / "sequences").is_dir() \
                and any(root.iterdir()):
            raise BadInput(f"{root} is not a store (no {CATALOG_NAME}, no sequences/) and is not empty: a mistyped "
                           "root would be turned into a store", "set store.root (or --root) to the store's folder; "
                           "a new store needs a new or empty one")
        return cls(root, quota_bytes=s.quota_bytes, free_low_bytes=s.free_low_bytes,
                   free_high_bytes=s.free_high_bytes, reserve_bytes=s.reserve_bytes, **kw)  # type: ignore[arg-type]

    def hold_recording_lock(self) -> None:
        """For the one process that records into this store and repairs it (lock.py says why); released
        by close()."""
        self.recording_lock.acquire()

    def close(self) -> None:
        self.recording_lock.release()
        self.catalog.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def path_of(self, row: SequenceRow) -> Path:
        return self.root / row.file

    # --- recording -------------------------------------------------------------------------------

    def begin(self, sequence_id: str, *, start_ns: int, source: str, cameras: tuple[str, ...]) -> Path:
        """Catalogue a sequence about to be recorded; returns the final path (the writer adds .part)."""
        _check_id(sequence_id)
        path = self.sequences_dir / f"{sequence_id}.mcap"
        with self.catalog.transaction():
            if self.catalog.sequence(sequence_id) is not None:
                raise BadInput(f"sequence {sequence_id} already exists in the store")
            self.catalog.insert_sequence(SequenceRow(
                id=sequence_id, file=str(path.relative_to(self.root)), content_sha256=None, bytes=0,
                start_ns=start_ns, end_ns=start_ns, keyframes=0, source=source, cameras=cameras, classes={},
                annotated_classes=(), sim_version=None, state="open", integrity="ok", integrity_note=None,
                added_ns=self.clock()))
        return path

    def finish(self, sequence_id: str, *, integrity: str = "ok", note: str | None = None,
               summary: dict | None = None) -> SequenceRow:
        """Mark a recorded sequence complete once its file has its final name.

        `summary` is the writer's own account of the file (SequenceWriter.summary()); without it the
        file is read back to describe it.
        """
        row = self._row(sequence_id)
        fields = summary if summary is not None else _describe(self.path_of(row))
        with self.catalog.transaction():
            self.catalog.update_sequence(sequence_id, state="complete", integrity=integrity, integrity_note=note,
                                         **fields)
        return self._row(sequence_id)

    def abort(self, sequence_id: str) -> None:
        """Forget a recording that never got going (its file could not even be started)."""
        row = self._row(sequence_id)
        if row.state != "open":
            raise BadInput(f"sequence {sequence_id} is not being recorded")
        durable.durable_unlink(self.path_of(row).with_name(Path(row.file).name + fmt.PART_SUFFIX))
        with self.catalog.transaction():
            self.catalog.delete_sequence_rows(sequence_id)

    # --- adding existing files (packs, imports) --------------------------------------------------

    def add_file(self, src: str | os.PathLike[str], *, source: str | None = None) -> SequenceRow:
        """Copy a complete sequence file into the store and catalogue it. Idempotent for the same content."""
        src = Path(src)
        if not src.exists():
            raise InputMissing(src, "sequence file")
        info = sequence_info(src)
        if not info["complete"]:
            raise BadInput(f"{src} is torn ({info['torn']['problem']})", "run `edge-omen seq recover` on it first")
        sequence_id = info["sequence_id"]
        _check_id(sequence_id)
        digest = file_sha256(src)
        existing = self.catalog.sequence(sequence_id)
        if existing is not None:
            if existing.content_sha256 == digest:
                return existing
            raise BadInput(f"sequence {sequence_id} is already in the store with different content",
                           "sequence ids must be unique")
        dst = self.sequences_dir / f"{sequence_id}.mcap"
        tmp = self.sequences_dir / f".{sequence_id}.mcap{durable.TEMP_SUFFIX}"
        try:
            with open(src, "rb") as i, durable.create_file(tmp, named=dst) as o:
                shutil.copyfileobj(i, o, HASH_CHUNK_BYTES)
                durable.fsync_file(o)
            durable.durable_replace(tmp, dst)
        except OSError as e:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise durable.os_error(e, dst, "free space, or lower store.quota_bytes so retention leaves more room") from e
        fields = _describe(dst, info, digest)
        if source is not None:
            fields["source"] = source
        with self.catalog.transaction():
            self.catalog.insert_sequence(SequenceRow(id=sequence_id, file=str(dst.relative_to(self.root)),
                                                     state="complete", integrity="ok", integrity_note=None,
                                                     added_ns=self.clock(), **fields))
        return self._row(sequence_id)

    # --- queries ---------------------------------------------------------------------------------

    def get(self, sequence_id: str) -> SequenceRow:
        return self._row(sequence_id)

    def find_by_hash(self, sha256: str) -> SequenceRow | None:
        return self.catalog.sequence_by_hash(sha256)

    def usage(self) -> Usage:
        held = self.held()
        return Usage(sequences=self.catalog.count(), bytes=held.files, pinned_bytes=self.catalog.pinned_bytes(),
                     quota_bytes=self.quota_bytes, free_bytes=free_bytes(self.statvfs, self.root),
                     alarms=self.catalog.alarms(), quarantine_bytes=held.quarantine, label_bytes=held.labels,
                     pack_bytes=held.packs, held_bytes=held.total, bookkeeping_bytes=self.bookkeeping_bytes())

    def held(self, quarantined: list[tuple[float, Path, int]] | None = None) -> Held:
        """What the quota counts now; `quarantined`: quarantined()'s listing, when the caller has it."""
        aside = self.quarantined() if quarantined is None else quarantined
        return Held(self.catalog.total_bytes(), self.catalog.label_bytes(), sum(n for _, _, n in aside),
                    self.pack_bytes())

    def pack_bytes(self) -> int:
        """Held until a pack's step ends (packs/files.py tidies them); retention cannot free them."""
        return folder_bytes(self.packs_dir)

    def bookkeeping_bytes(self) -> int:
        names = (CATALOG_NAME, f"{CATALOG_NAME}-wal", f"{CATALOG_NAME}-shm", mirror.MIRROR_NAME, reserve.RESERVE_NAME)
        total = 0
        for name in names:
            with contextlib.suppress(OSError):
                total += (self.root / name).stat().st_size
        return total

    # --- pins ------------------------------------------------------------------------------------

    def pin(self, sequence_id: str, reason: str, ref: str = "", *, mirrored: bool = True) -> None:
        """Protect a sequence from eviction. Refused (PinRefused) if pinned data would exceed the quota.
        mirrored=False: the caller pins many and calls write_mirror() once after."""
        if reason not in PIN_REASONS:
            raise BadInput(f"pin reason {reason!r} is not one of {', '.join(PIN_REASONS)}")
        row = self._row(sequence_id)
        if row.state == "deleting":
            raise BadInput(f"sequence {sequence_id} is being deleted")
        with self.catalog.transaction():
            already = bool(self.catalog.pins(sequence_id))
            pinned = self.catalog.pinned_bytes() + (0 if already else row.bytes + self.catalog.label_bytes(sequence_id))
            packs = self.pack_bytes()
            refused = pinned + packs > self.quota_bytes
            if refused:
                msg = (f"pinning {sequence_id} would make pinned data {pinned} B"
                       + (f" and pack files {packs} B" if packs else "") + f" exceed the quota {self.quota_bytes} B")
                self.catalog.raise_alarm("pins_exceed_quota", msg, self.clock())
            else:
                self.catalog.add_pin(Pin(sequence_id, reason, ref, self.clock()))
        if refused:
            raise PinRefused(msg, "raise store.quota_bytes or unpin something")
        if mirrored:
            self.write_mirror()

    def unpin(self, sequence_id: str, reason: str | None = None, ref: str | None = None, *,
              mirrored: bool = True) -> int:
        self._row(sequence_id)
        with self.catalog.transaction():
            n = self.catalog.remove_pins(sequence_id, reason, ref)
            self._settle_pin_alarm()
        if n and mirrored:
            self.write_mirror()
        return n

    def release_pins(self, reason: str, ref: str) -> int:
        """Every pin with this reason and reference, inside the caller's catalog transaction (a finished
        job releases its pack's pins in the transaction that finishes it); the caller writes the mirror."""
        n = self.catalog.remove_pins(None, reason, ref)
        self._settle_pin_alarm()
        return n

    def settle_pin_alarm(self) -> None:
        """After pack files were removed (a finished job's), which may make the pins fit again."""
        with self.catalog.transaction():
            self._settle_pin_alarm()

    def _settle_pin_alarm(self) -> None:
        if self.catalog.pinned_bytes() + self.pack_bytes() <= self.quota_bytes:
            self.catalog.clear_alarm("pins_exceed_quota")

    # --- label sets ------------------------------------------------------------------------------

    def write_label_set(self, ls: LabelSet) -> LabelSetRow:
        """Write a new version of a label set beside its sequence (file first, then the catalog)."""
        self._row(ls.sequence_id)
        _check_id(ls.name)
        validate(ls)
        versions = [r.version for r in self.catalog.label_sets(ls.sequence_id, ls.name)]
        version = max(versions, default=0) + 1
        folder = durable.make_dirs(self.labels_dir / ls.sequence_id)
        path = folder / f"{ls.name}.v{version}.json"
        stamped = LabelSet(**{**ls.__dict__, "version": version})
        durable.atomic_write_json(path, to_json(stamped))
        row = LabelSetRow(sequence_id=ls.sequence_id, name=ls.name, version=version,
                          file=str(path.relative_to(self.root)), producer=ls.producer, classes=ls.classes,
                          boxes=ls.boxes, created_ns=self.clock(), bytes=path.stat().st_size)
        with self.catalog.transaction():
            self.catalog.insert_label_set(row)
        return row

    def label_sets(self, sequence_id: str | None = None, name: str | None = None) -> list[LabelSetRow]:
        return self.catalog.label_sets(sequence_id, name)

    def latest_label_set(self, sequence_id: str, name: str) -> LabelSetRow | None:
        rows = self.catalog.label_sets(sequence_id, name)
        return rows[-1] if rows else None

    def read_label_set(self, row: LabelSetRow) -> LabelSet:
        return read_label_set(self.root / row.file)

    # --- deletion --------------------------------------------------------------------------------

    def delete(self, sequence_id: str, *, force: bool = False) -> int:
        """Remove a sequence and its label sets, journalled: mark, remove files, drop rows. Returns bytes freed."""
        row = self._row(sequence_id)
        if row.state == "open":
            raise BadInput(f"sequence {sequence_id} is being recorded")
        if self.catalog.pins(sequence_id) and not force:
            raise BadInput(f"sequence {sequence_id} is pinned", "unpin it first")
        freed = row.bytes + self.catalog.label_bytes(sequence_id)
        with self.catalog.transaction():
            self.catalog.update_sequence(sequence_id, state="deleting")
        self._remove_files(row)
        return freed

    def _remove_files(self, row: SequenceRow) -> None:
        for ls in self.catalog.label_sets(row.id):
            durable.durable_unlink(self.root / ls.file)
        folder = self.labels_dir / row.id
        durable.durable_unlink(self.path_of(row))
        durable.durable_unlink(self.path_of(row).with_name(Path(row.file).name + fmt.PART_SUFFIX))
        if folder.exists() and not any(folder.iterdir()):
            folder.rmdir()
            durable.fsync_dir(self.labels_dir)
        with self.catalog.transaction():
            pinned = self.catalog.delete_sequence_rows(row.id)
        if pinned:
            self.write_mirror()

    def quarantine(self, path: Path, reason: str) -> Path:
        """Move an unreadable file out of the way, with a note saying why."""
        dst = self.quarantine_dir / path.name
        n = 1
        while dst.exists():
            dst = self.quarantine_dir / f"{path.name}.{n}"
            n += 1
        durable.atomic_write(dst.with_name(dst.name + REASON_SUFFIX), reason + "\n")
        durable.durable_replace(path, dst)
        durable.fsync_dir(path.parent)
        return dst

    def quarantined(self) -> list[tuple[float, Path, int]]:
        """(set aside at, file, bytes with its reason) for each file in quarantine/, oldest first."""
        out = []
        for p in self.quarantine_dir.iterdir():
            if p.name.endswith(REASON_SUFFIX) or not p.is_file():
                continue
            reason = p.with_name(p.name + REASON_SUFFIX)
            try:
                st, rs = p.stat(), reason.stat() if reason.exists() else None
            except FileNotFoundError:  # dropped meanwhile
                continue
            out.append((rs.st_mtime if rs else st.st_mtime, p, st.st_size + (rs.st_size if rs else 0)))
        return sorted(out)

    def drop_quarantined(self, path: Path) -> None:
        for p in (path.with_name(path.name + REASON_SUFFIX), path):
            if p.exists():
                durable.durable_unlink(p)

    def _row(self, sequence_id: str) -> SequenceRow:
        row = self.catalog.sequence(sequence_id)
        if row is None:
            raise InputMissing(sequence_id, "sequence", "`edge-omen store ls` lists the ones in the store")
        return row


def _describe(path: Path, info: dict | None = None, digest: str | None = None) -> dict:
    """Catalog fields read from a finished file."""
    info = info or sequence_info(path)
    return dict(content_sha256=digest or file_sha256(path), bytes=info["bytes"],
                start_ns=info["start_ns"] or 0, end_ns=info["end_ns"] or 0, keyframes=info["keyframes"],
                source=info["source"], cameras=tuple(info["cameras"]),
                classes={k: v["boxes"] for k, v in info["classes"].items()},
                annotated_classes=tuple(info["annotated_classes"]), sim_version=info["sim_version"])


def _check_id(name: str) -> None:
    """Ids become file names: keep them to a safe alphabet."""
    ok = name and len(name) <= 128 and all(c.isalnum() or c in "-_." for c in name) and not name.startswith(".")
    if not ok:
        raise BadInput(f"id {name!r} is not a safe name (letters, digits, '-', '_', '.'; at most 128)")

