"""Shared by the store tests: a fake disk, recording through the store, the consistency check, power cuts."""

import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from edge_omen import durable
from edge_omen.sequence.sample import SAMPLE_START_NS, write_sample_sequence
from edge_omen.store.store import Store


class FakeDisk:
    """statvfs for a filesystem of `capacity` bytes holding the store's sequence files plus `other` bytes."""

    def __init__(self, root: Path, capacity: int, other: int = 0) -> None:
        self.root, self.capacity, self.other = root, capacity, other

    def __call__(self, path: str) -> os.statvfs_result:
        used = sum(p.stat().st_size for p in (self.root / "sequences").iterdir()) + self.other
        free = max(0, self.capacity - used)
        return os.statvfs_result((4096, 1, free, free, free, 0, 0, 0, 0, 255))


def record(store: Store, sequence_id: str, index: int = 0, keyframes: int = 4, **kw) -> Path:
    """Record a sample sequence through the store, as the recorder does: begin, write, finish."""
    start = SAMPLE_START_NS + index * 10**11
    path = store.begin(sequence_id, start_ns=start, source="sim", cameras=("CAM_FRONT", "CAM_BACK"))
    write_sample_sequence(path, keyframes=keyframes, start_ns=start, **kw)
    store.finish(sequence_id)
    return path


def assert_consistent(store: Store) -> None:
    """Catalog and files agree: every row's file exists with its size, every file has a row."""
    rows = store.catalog.sequences()
    assert all(r.state == "complete" for r in rows), [(r.id, r.state) for r in rows]
    for r in rows:
        p = store.path_of(r)
        assert p.exists() and p.stat().st_size == r.bytes, r.id
    files = {str(p.relative_to(store.root)) for p in store.sequences_dir.iterdir()}
    assert files == {r.file for r in rows}, files ^ {r.file for r in rows}
    labels = {str(p.relative_to(store.root)) for p in store.labels_dir.rglob("*") if p.is_file()}
    assert labels == {ls.file for ls in store.label_sets()}
    assert all(ls.bytes == (store.root / ls.file).stat().st_size for ls in store.label_sets())
    leftovers = [p for p in store.root.rglob("*") if p.name.endswith((".tmp", ".part", ".recovering"))]
    assert not [p for p in leftovers if p.parent != store.quarantine_dir], leftovers


def power_cuts(tmp_path: Path, setup: Callable[[Path], Store], action: Callable[[Store], object]
               ) -> Iterator[tuple[int, Store]]:
    """Cut the power at each durable operation `action` makes on a store from `setup` (and once after
    its end), each time on a new store; yields the cut and the store the cut left, for a restart."""
    s = setup(tmp_path / "probe")
    with durable.simulate(durable.Faults()) as probe:
        action(s)
    s.close()
    assert probe.ops > 0
    for cut in range(1, probe.ops + 1):
        s = setup(tmp_path / f"s{cut}")
        faults = durable.Faults(cut_at_op=cut)
        with pytest.raises(durable.PowerCut), durable.simulate(faults):
            action(s)
            raise durable.PowerCut("after the end")
        faults.cut()
        yield cut, s


def lose_catalog(root: Path, how: str = "deleted") -> None:
    """The catalog gone with its WAL files ("deleted"), or left as a 0-byte file ("empty")."""
    for suffix in ("", "-wal", "-shm"):
        (root / f"catalog.sqlite{suffix}").unlink(missing_ok=True)
    if how == "empty":
        (root / "catalog.sqlite").write_bytes(b"")


def damage_page(path: Path, page: int) -> None:
    """Overwrite one 4 KiB SQLite page (1-based) with garbage, as a bad sector would."""
    with open(path, "r+b") as f:
        f.seek((page - 1) * 4096)
        f.write(b"\x07" * 4096)
