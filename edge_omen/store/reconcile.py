"""Make the catalog and the files agree again after a crash or power cut (run at start-up).

Finishes journalled deletions, recovers torn recordings (`NAME.mcap.part`), completes recordings
whose rename happened but whose catalog update did not, adopts complete files the catalog does not
know, marks catalogued files that are gone, quarantines files that cannot be read, and removes
temporary files left by interrupted atomic writes. On a catalog made new (lost or damaged), the pins
come back from the mirror once the files are adopted; then the mirror is brought up to date.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Set
from dataclasses import dataclass, field
from pathlib import Path

from .. import durable
from ..errors import BadInput, TruncatedInput
from ..sequence import format as fmt
from ..sequence.recover import recover
from . import mirror
from .catalog import LabelSetRow
from .labels import read_label_set
from .store import Store, _describe


@dataclass
class ReconcileReport:
    finished_deletions: list[str] = field(default_factory=list)
    recovered: list[dict] = field(default_factory=list)  # {"id", "keyframes", "lost"}
    completed: list[str] = field(default_factory=list)
    dropped_open: list[str] = field(default_factory=list)
    adopted: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    quarantined: list[dict] = field(default_factory=list)  # {"file", "reason"}
    label_sets_adopted: list[str] = field(default_factory=list)
    label_sets_dropped: list[str] = field(default_factory=list)
    temp_files_removed: int = 0
    pins_restored: int = 0
    pins_not_restored: list[str] = field(default_factory=list)  # pinned sequences gone from the store
    issuers_restored: list[str] = field(default_factory=list)
    packs_restored: list[str] = field(default_factory=list)

    @property
    def changed(self) -> bool:
        return any(v for k, v in self.__dict__.items())


def reconcile(store: Store, on_adopt: Callable[[int, int], None] | None = None) -> ReconcileReport:
    """on_adopt(done, total): after each file the catalog did not know is read and hashed, the slow part
    of rebuilding a lost catalog (every sequence of the store)."""
    rep = ReconcileReport()
    if store.catalog_moved_aside:
        rep.quarantined.append(store.catalog_moved_aside)
    cat = store.catalog
    for row in cat.sequences("state = 'deleting'"):
        store._remove_files(row)
        rep.finished_deletions.append(row.id)
    rep.temp_files_removed = _remove_temp_files(store)

    for part in sorted(store.sequences_dir.glob("*.mcap" + fmt.PART_SUFFIX)):
        recover_recording(store, part, rep)
    for row in cat.sequences("state = 'open'"):
        if store.path_of(row).exists():
            store.finish(row.id)
            rep.completed.append(row.id)
        else:
            with cat.transaction():
                cat.delete_sequence_rows(row.id)
            rep.dropped_open.append(row.id)

    known = {row.file for row in cat.sequences()}
    unknown = [p for p in sorted(store.sequences_dir.glob("*.mcap")) if str(p.relative_to(store.root)) not in known]
    delivered = _pack_files(store) if unknown else set()
    for i, path in enumerate(unknown):
        _adopt(store, path, rep, delivered=delivered)
        if on_adopt is not None:
            on_adopt(i + 1, len(unknown))
    for row in cat.sequences("state = 'complete' AND integrity != 'missing'"):
        if not store.path_of(row).exists():
            with cat.transaction():
                cat.update_sequence(row.id, integrity="missing", integrity_note="file not found at start-up")
            rep.missing.append(row.id)

    _reconcile_label_sets(store, rep)
    _restore_pins(store, rep)
    store.write_mirror()
    return rep


def _restore_pins(store: Store, rep: ReconcileReport) -> None:
    rep.issuers_restored = list(store.issuers_restored)
    rep.packs_restored = list(store.packs_restored)
    try:
        restored = mirror.finish_restore(store.catalog)
    except BadInput as e:
        store.quarantine_mirror(str(e))
        restored = None
    if store.mirror_quarantined:
        rep.quarantined.append({"file": mirror.MIRROR_NAME, "reason": store.mirror_quarantined})
    if restored is not None:
        rep.pins_restored = restored.pins
        rep.pins_not_restored = list(restored.not_restored)


def recover_recording(store: Store, part: Path, rep: ReconcileReport | None = None) -> None:
    """Turn a torn recording (NAME.mcap.part) into a complete, catalogued sequence, or drop it if empty."""
    rep = rep if rep is not None else ReconcileReport()
    sequence_id = part.name[: -len(".mcap" + fmt.PART_SUFFIX)]
    final = part.with_name(f"{sequence_id}.mcap")
    row = store.catalog.sequence(sequence_id)
    try:
        report = recover(part, final, overwrite=True)  # the catalogue row is the .part's: its final name is ours
    except TruncatedInput:  # torn before anything usable was written: nothing to keep
        durable.durable_unlink(part)
        if row is not None and row.state == "open":
            with store.catalog.transaction():
                store.catalog.delete_sequence_rows(sequence_id)
        rep.dropped_open.append(sequence_id)
        return
    except BadInput as e:
        store.quarantine(part, f"torn recording could not be recovered: {e}")
        rep.quarantined.append({"file": part.name, "reason": str(e)})
        if row is not None and row.state == "open":
            with store.catalog.transaction():
                store.catalog.delete_sequence_rows(sequence_id)
        return
    durable.durable_unlink(part)
    lost = report.lost_anything
    damage = "a damaged" if report.length_corrupt else "a torn"
    note = (f"recovered from {damage} recording: {report.keyframes} keyframes kept; {report.tail_problem}"
            if lost else None)
    if row is not None:
        store.finish(sequence_id, integrity="recovered" if lost else "ok", note=note)
    else:
        _adopt(store, final, rep, integrity="recovered" if lost else "ok", note=note)
    rep.recovered.append({"id": sequence_id, "keyframes": report.keyframes, "lost": lost})


def _pack_files(store: Store) -> set[str]:
    """The content hashes of every file the accepted packs delivered (from their manifests, which a
    rebuilt catalog has back from the mirror): a sequence a pack brought is source 'pack', whatever
    the file itself says it was recorded as."""
    hashes = set()
    for (text,) in store.catalog.db.execute("SELECT manifest FROM packs WHERE manifest IS NOT NULL"):
        try:
            hashes.update(str(f["sha256"]) for f in json.loads(text)["files"])
        except (ValueError, TypeError, KeyError):  # a row only a newer build wrote: its files keep their source
            continue
    return hashes


def _adopt(store: Store, path: Path, rep: ReconcileReport, integrity: str = "ok", note: str | None = None,
           delivered: Set[str] = frozenset()) -> None:
    from .catalog import SequenceRow

    try:
        fields = _describe(path)
    except BadInput as e:
        store.quarantine(path, f"unreadable sequence: {e}")
        rep.quarantined.append({"file": path.name, "reason": str(e)})
        return
    if fields["content_sha256"] in delivered:
        fields["source"] = "pack"
    sequence_id = path.name[: -len(".mcap")]
    with store.catalog.transaction():
        store.catalog.insert_sequence(SequenceRow(id=sequence_id, file=str(path.relative_to(store.root)),
                                                  state="complete", integrity=integrity, integrity_note=note,
                                                  added_ns=store.clock(), **fields))
    rep.adopted.append(sequence_id)


def _reconcile_label_sets(store: Store, rep: ReconcileReport) -> None:
    cat = store.catalog
    for row in cat.label_sets():
        path = store.root / row.file
        if not path.exists():
            with cat.transaction():
                cat.db.execute("DELETE FROM label_sets WHERE file = ?", (row.file,))
            rep.label_sets_dropped.append(row.file)
        elif row.bytes is None:  # catalogued before schema 5, which made the quota count label sets
            with cat.transaction():
                cat.db.execute("UPDATE label_sets SET bytes = ? WHERE file = ?", (path.stat().st_size, row.file))
    known = cat.label_set_files()
    for path in sorted(store.labels_dir.glob("*/*.json")):
        rel = str(path.relative_to(store.root))
        if rel in known:
            continue
        try:
            ls = read_label_set(path)
        except BadInput:
            store.quarantine(path, "unreadable label set")
            rep.quarantined.append({"file": rel, "reason": "unreadable label set"})
            continue
        if cat.sequence(ls.sequence_id) is None or path.parent.name != ls.sequence_id:
            durable.durable_unlink(path)  # its sequence is gone: the labels have nothing to label
            rep.label_sets_dropped.append(rel)
            continue
        with cat.transaction():
            cat.insert_label_set(LabelSetRow(sequence_id=ls.sequence_id, name=ls.name, version=ls.version,
                                             file=rel, producer=ls.producer, classes=ls.classes, boxes=ls.boxes,
                                             created_ns=store.clock(), bytes=path.stat().st_size))
        rep.label_sets_adopted.append(rel)


def _remove_temp_files(store: Store) -> int:
    n = 0
    for folder in (store.sequences_dir, store.labels_dir, store.quarantine_dir, store.root):
        for tmp in [*folder.glob(f".*{durable.TEMP_SUFFIX}"), *folder.glob("*/.*" + durable.TEMP_SUFFIX),
                    *folder.glob(".*.recovering")]:
            if durable.durable_unlink(tmp):
                n += 1
    return n

