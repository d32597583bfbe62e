"""A directory of sequences, or sequence files, named on a command line -> the sequence paths.

Every command that reads sequences (training, evaluation, splits, export, packs, the segmenter, the
world's mix) takes its inputs through here, so an empty folder or a missing path is refused the same
way everywhere.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Iterable

from ..errors import BadInput, InputMissing, unreadable

log = logging.getLogger("edge_omen.sequence")


def _warn_if_unfinished(folders: set[Path]) -> None:
    """A folder a cut-off `sim generate` left is usable (its finished files are whole) but not the dataset
    asked for: say so on the log rather than train on part of it unknowingly."""
    from ..sim.generate import unfinished

    for folder in sorted(folders):
        note = unfinished(folder)
        if note:
            log.warning("event=dataset_unfinished %s", note)


def find_sequences(sources: str | os.PathLike[str] | Iterable[str | os.PathLike[str]]) -> list[Path]:
    """A directory (all *.mcap under it) or files -> sorted, de-duplicated sequence paths."""
    items = [sources] if isinstance(sources, (str, os.PathLike)) else list(sources)
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = _walk(p)
            _warn_if_unfinished({f.parent for f in found})
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise InputMissing(p, "sequence file or directory")
    seen: set[Path] = set()
    unique = []
    for p in out:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            unique.append(p)
    if not unique:
        raise BadInput(f"no sequence files (*.mcap) in {', '.join(str(i) for i in items)}")
    return unique


def _walk(folder: Path) -> list[Path]:
    """Every *.mcap under `folder`; a folder this user may not list is an error, not silently skipped
    (rglob skips it, and the data looks smaller, or empty, for no reason a user can see)."""
    def refuse(e: OSError) -> None:
        raise unreadable(e, e.filename, "folder")

    found = []
    for top, dirs, files in os.walk(folder, onerror=refuse):
        dirs.sort()
        found += [Path(top) / f for f in files if f.endswith(".mcap")]
    return sorted(found)
