"""Check every stored file against its catalog row: a sequence present, of the same size and hash, every
chunk's CRC good; each of its label sets present, valid (finite boxes of its classes) and as large as
catalogued. A bad label set is reported on its own: the sequence's integrity is about its file."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import BadInput
from ..sequence.reader import SequenceReader
from .catalog import LabelSetRow
from .store import Store, file_sha256


@dataclass(frozen=True)
class Verdict:
    sequence_id: str
    ok: bool
    problem: str | None
    label_set: str | None = None  # set: this verdict is about that label-set file of the sequence


def verify(store: Store, ids: list[str] | None = None) -> list[Verdict]:
    rows = [store.get(i) for i in ids] if ids else store.catalog.sequences("state = 'complete'")
    out = []
    for row in rows:
        problem = _check(store, row)
        integrity = "ok" if problem is None else ("missing" if problem.startswith("file missing") else "corrupt")
        if integrity == "ok" and row.integrity == "recovered":
            integrity = "recovered"  # still complete now, but it lost data once: keep saying so
        if (integrity, problem) != (row.integrity, row.integrity_note) and not (
                integrity == "recovered" and problem is None):
            with store.catalog.transaction():
                store.catalog.update_sequence(row.id, integrity=integrity, integrity_note=problem)
        out.append(Verdict(row.id, problem is None, problem))
        for ls in store.label_sets(row.id):
            ls_problem = _check_label_set(store, ls)
            out.append(Verdict(row.id, ls_problem is None, ls_problem, ls.file))
    return out


def _check_label_set(store: Store, row: LabelSetRow) -> str | None:
    try:
        ls = store.read_label_set(row)
    except BadInput as e:
        return str(e)
    if ls.sequence_id != row.sequence_id or ls.boxes != row.boxes:
        return (f"holds {ls.boxes} boxes of sequence {ls.sequence_id}, the catalog {row.boxes} of "
                f"{row.sequence_id}")
    return None


def _check(store: Store, row) -> str | None:  # type: ignore[no-untyped-def]
    path = store.path_of(row)
    if not path.exists():
        return f"file missing: {path}"
    size = path.stat().st_size
    if size != row.bytes:
        return f"size {size} B differs from the catalog's {row.bytes} B"
    if row.content_sha256 and file_sha256(path) != row.content_sha256:
        return "content hash differs from the catalog's"
    try:
        reader = SequenceReader(path)
        for _ in reader.messages():
            pass
    except BadInput as e:
        return str(e)
    assert reader.scan_state is not None
    if not reader.scan_state.complete:
        return f"torn: {reader.scan_state.tail_problem}"
    return None
