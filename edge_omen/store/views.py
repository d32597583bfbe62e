"""Dataset views: which stored sequences (and which of their label sets) a training run uses.

A view is a plain list of items; `label_source` turns it into the hook the model's dataset takes
(`edge_omen.train.data.LabelSource`), so the dataset merges each sequence's label set over, or
instead of, its own annotations without knowing about the store.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ..errors import BadInput
from .catalog import LabelSetRow, SequenceRow
from .store import Store


@dataclass(frozen=True)
class ViewItem:
    sequence: SequenceRow
    path: Path
    label_set: LabelSetRow | None  # None: the file's own annotations only


def select(store: Store, *, ids: list[str] | None = None, annotated: str | None = None, source: str | None = None,
           since_ns: int | None = None, until_ns: int | None = None, pinned: str | None = None,
           pin_ref: str | None = None, label_set: str | None = None, require_label_set: bool = False
           ) -> list[ViewItem]:
    """Complete, readable sequences matching every given filter, oldest first.

    annotated: the sequence's annotations cover this class. pinned / pin_ref: it holds a pin with that
    reason (and reference). label_set: attach the latest version of that label set, where there is one
    (with `require_label_set`, leave out sequences without it).
    """
    where, params = ["state = 'complete'", "integrity IN ('ok', 'recovered')"], []
    if ids is not None:
        where.append(f"id IN ({', '.join('?' * len(ids))})")
        params += ids
    if annotated is not None:
        where.append("EXISTS (SELECT 1 FROM json_each(sequences.annotated_classes) WHERE value = ?)")
        params.append(annotated)
    if source is not None:
        where.append("source = ?")
        params.append(source)
    if since_ns is not None:
        where.append("start_ns >= ?")
        params.append(since_ns)
    if until_ns is not None:
        where.append("start_ns < ?")
        params.append(until_ns)
    if pinned is not None:
        sub = "SELECT sequence_id FROM pins WHERE reason = ?" + (" AND ref = ?" if pin_ref is not None else "")
        where.append(f"id IN ({sub})")
        params += [pinned] + ([pin_ref] if pin_ref is not None else [])
    rows = store.catalog.sequences(" AND ".join(where), tuple(params))
    if ids is not None:
        missing = set(ids) - {r.id for r in rows}
        if missing:
            raise BadInput(f"sequences not in the store (or not complete): {', '.join(sorted(missing))}")
    items = []
    for r in rows:
        ls = store.latest_label_set(r.id, label_set) if label_set else None
        if require_label_set and ls is None:
            continue
        items.append(ViewItem(r, store.path_of(r), ls))
    return items


def label_source(store: Store, items: list[ViewItem], replace_classes: tuple[str, ...] = ()
                 ) -> Callable[[Path, Any], Any]:
    """The dataset's label hook for these items: their label sets, read on first use."""
    from ..train.data import ExtraLabels  # the model's dataset defines what it accepts

    by_path = {it.path.resolve(): it for it in items if it.label_set is not None}

    def source(path: Path, meta: Any) -> ExtraLabels | None:
        it = by_path.get(Path(path).resolve())
        if it is None:
            return None
        ls = store.read_label_set(it.label_set)  # type: ignore[arg-type]
        return ExtraLabels(keyframes=ls.keyframes, replace_classes=replace_classes)

    return source
