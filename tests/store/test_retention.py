import pytest

from edge_omen.errors import DiskError
from edge_omen.store.retention import enforce
from edge_omen.store.store import Store, free_bytes

from store_helpers import FakeDisk, assert_consistent, record


def _store(tmp_path, n, **kw):
    s = Store(tmp_path / "s", **kw)
    for i in range(n):
        record(s, f"seq-{i:02d}", i, keyframes=2)
    return s


def test_tiny_quota_evicts_exactly_the_oldest_unpinned(tmp_path):
    s = _store(tmp_path, 8, quota_bytes=10**9)
    size = s.get("seq-00").bytes
    s.pin("seq-00", "replay", "b1")
    s.pin("seq-03", "validation")
    s.quota_bytes = size * 4 + size // 2  # room for four and a half sequences
    report = enforce(s)
    assert report.evicted == ["seq-01", "seq-02", "seq-04", "seq-05"]
    assert sorted(r.id for r in s.catalog.sequences()) == ["seq-00", "seq-03", "seq-06", "seq-07"]
    assert report.alarm is None and s.catalog.total_bytes() <= s.quota_bytes
    assert enforce(s).evicted == []  # nothing more to do
    assert_consistent(s)


def test_open_sequences_are_never_evicted(tmp_path):
    s = _store(tmp_path, 3, quota_bytes=10**9)
    s.begin("live", start_ns=0, source="drive", cameras=("CAM_FRONT",))  # the oldest, but still recording
    s.quota_bytes = 1
    report = enforce(s)
    assert report.evicted == ["seq-00", "seq-01", "seq-02"]
    assert s.get("live").state == "open"


def test_free_space_watermarks_have_hysteresis(tmp_path):
    s = _store(tmp_path, 10, quota_bytes=10**9)
    size = s.get("seq-00").bytes
    used = s.catalog.total_bytes()
    disk = FakeDisk(s.root, capacity=used + 100 * size)
    s.statvfs = disk
    s.free_low_bytes, s.free_high_bytes = 2 * size, 5 * size
    assert enforce(s).evicted == []  # plenty free
    disk.other = 100 * size - int(1.5 * size)  # something else filled the disk: 1.5 sequences free
    report = enforce(s)
    # below the low mark: evict until the high mark (5 sequences) is free again, not just the low one
    assert report.evicted == ["seq-00", "seq-01", "seq-02", "seq-03"]
    assert 5 * size <= disk(str(s.root)).f_bavail * 4096
    disk.other += size  # now between the marks: no eviction (hysteresis)
    assert enforce(s).evicted == []
    assert_consistent(s)


def test_pins_alone_over_the_quota_raise_an_alarm_and_delete_nothing_pinned(tmp_path):
    s = _store(tmp_path, 3, quota_bytes=10**9)
    for i in range(3):
        s.pin(f"seq-{i:02d}", "pack", "p1")
    s.quota_bytes = s.get("seq-00").bytes
    report = enforce(s)
    assert report.evicted == [] and "nothing left to evict" in report.alarm
    assert "store_over_bounds" in s.usage().alarms and s.catalog.count() == 3
    s.quota_bytes = 10**9
    assert enforce(s).alarm is None and "store_over_bounds" not in s.usage().alarms


def test_quarantined_files_count_toward_the_quota_and_go_first_oldest_first(tmp_path):
    import os

    s = _store(tmp_path, 4, quota_bytes=10**9)
    size = s.get("seq-00").bytes
    for i, name in enumerate(("old.mcap", "new.mcap")):
        junk = s.sequences_dir / name
        junk.write_bytes(b"x" * size)
        aside = s.quarantine(junk, "unreadable sequence: not an MCAP file")
        when = 1_700_000_000 + i
        os.utime(aside.with_name(aside.name + ".reason.txt"), (when, when))
    assert [p.name for _, p, _ in s.quarantined()] == ["old.mcap", "new.mcap"]
    held = s.usage().quarantine_bytes
    assert size * 2 < held < size * 2 + 200  # the files and their reasons
    s.quota_bytes = s.catalog.total_bytes() + held // 2  # room for the sequences and one of the two
    report = enforce(s)
    assert report.quarantine_dropped == ["old.mcap"] and report.evicted == []
    assert sorted(p.name for p in s.quarantine_dir.iterdir()) == ["new.mcap", "new.mcap.reason.txt"]
    s.quota_bytes = s.catalog.total_bytes() - size // 2  # now a sequence must go too, after the other file
    report = enforce(s)
    assert report.quarantine_dropped == ["new.mcap"] and report.evicted == ["seq-00"]
    assert not list(s.quarantine_dir.iterdir()) and s.usage().quarantine_bytes == 0
    assert_consistent(s)


def test_the_reserve_is_real_blocks_and_never_what_fills_a_disk(tmp_path):
    from edge_omen.store import reserve

    root = tmp_path / "r"
    root.mkdir()
    reserve.keep(root, 1 << 20, free=(1 << 21) - 1)  # not room for it twice over
    assert not (root / reserve.RESERVE_NAME).exists()
    reserve.keep(root, 1 << 20, free=1 << 21)
    st = (root / reserve.RESERVE_NAME).stat()
    assert st.st_size == 1 << 20 and st.st_blocks * 512 >= 1 << 20  # allocated, not sparse
    assert reserve.release(root) and not (root / reserve.RESERVE_NAME).exists() and not reserve.release(root)


def test_an_eviction_that_meets_a_full_disk_spends_the_reserve_and_goes_on(tmp_path, monkeypatch, caplog):
    """The catalog cannot journal a deletion on a disk with no byte free (test_full_disk.py does it on a
    real one); here the first deletion fails so while the reserve still holds its blocks."""
    from edge_omen.store import reserve

    s = _store(tmp_path, 4, quota_bytes=10**9, reserve_bytes=1 << 16)
    assert enforce(s).evicted == [] and (s.root / reserve.RESERVE_NAME).exists()
    delete = s.delete

    def full_while_reserved(sequence_id, **kw):
        if (s.root / reserve.RESERVE_NAME).exists():
            raise DiskError("disk full while writing the store catalog")
        return delete(sequence_id, **kw)

    monkeypatch.setattr(s, "delete", full_while_reserved)
    s.quota_bytes = s.get("seq-02").bytes + s.get("seq-03").bytes
    report = enforce(s)
    assert report.evicted == ["seq-00", "seq-01"] and "event=reserve_released" in caplog.text
    assert (s.root / reserve.RESERVE_NAME).exists()  # made again: the disk has room
    assert_consistent(s)
    (s.root / reserve.RESERVE_NAME).unlink()  # spent and not made again: the disk error is the caller's
    s.reserve_bytes, s.quota_bytes = 0, 1

    def full(sequence_id, **kw):
        raise DiskError("disk full while writing the store catalog")

    monkeypatch.setattr(s, "delete", full)
    with pytest.raises(DiskError):
        enforce(s)
    assert sorted(r.id for r in s.catalog.sequences()) == ["seq-02", "seq-03"]


def test_a_disk_full_of_other_data_keeps_the_newest_drives_above_the_low_mark(tmp_path, caplog):
    """The high mark cannot be had back (pins and other data hold the disk): evicting every unpinned
    drive for it would leave none, so retention frees only what the low mark needs, oldest first."""
    caplog.set_level("INFO", "edge_omen.store")
    s = _store(tmp_path, 10, quota_bytes=10**9)
    size = s.get("seq-00").bytes
    for i in range(7):
        s.pin(f"seq-{i:02d}", "replay", "b1", mirrored=False)
    disk = FakeDisk(s.root, capacity=s.catalog.total_bytes() + 100 * size)
    s.statvfs = disk
    s.free_low_bytes, s.free_high_bytes = 2 * size, 5 * size
    disk.other = 100 * size - int(1.5 * size)  # 1.5 free; the three unpinned would make 4.5, short of 5
    report = enforce(s)
    assert report.evicted == ["seq-07"] and report.alarm is None
    assert 2 * size <= free_bytes(disk, s.root) < 5 * size
    assert "event=retention_low_mark_only on=true" in caplog.text and s.low_mark_only
    caplog.clear()
    record(s, "seq-10", 10, keyframes=2)  # the next drive takes the room: the oldest unpinned one goes
    assert enforce(s).evicted == ["seq-08"]
    assert "retention_low_mark_only" not in caplog.text  # said once, not at every pass
    assert [r.id for r in s.catalog.eviction_candidates(10)] == ["seq-09", "seq-10"]
    for i in range(3):  # with more to evict the high mark can be had back, and hysteresis holds again
        s.unpin(f"seq-{i:02d}", mirrored=False)
    disk.other += free_bytes(disk, s.root) - int(1.5 * size)
    assert enforce(s).evicted == ["seq-00", "seq-01", "seq-02", "seq-09"]
    assert free_bytes(disk, s.root) >= 5 * size
    assert "event=retention_low_mark_only on=false" in caplog.text and not s.low_mark_only
    disk.other += free_bytes(disk, s.root) - int(1.5 * size)  # low again, and one drive short of the high mark
    caplog.clear()
    assert enforce(s).evicted == ["seq-10"] and s.low_mark_only and "on=true" in caplog.text
    disk.other = 0  # the other data is gone: space is not low at all, and the state ends with it
    caplog.clear()
    assert enforce(s).evicted == [] and not s.low_mark_only and "on=false" in caplog.text
    assert_consistent(s)


def _labels(s, sequence_id, n):
    from edge_omen.sequence.records import Box3D
    from edge_omen.store.labels import Label, LabelSet

    t = s.get(sequence_id).start_ns
    boxes = tuple(Label(Box3D(i + 1, "car", (5.0 + i, 1.0, 0.8), (4.0, 1.8, 1.5), 0.3, (1.0, 0.0), 1.0, 0.0), score=0.8)
                  for i in range(n))
    return s.write_label_set(LabelSet(sequence_id, "pseudo", ("car",), {"kind": "pseudo"}, {t: boxes}))


def test_label_sets_and_pack_files_count_toward_the_quota(tmp_path):
    """The quota bounds what the store holds, not only its sequence files: a sequence's label sets go
    with it (and count in what evicting it frees), and the files accepted packs keep are held too."""
    from edge_omen.store.store import PinRefused

    s = _store(tmp_path, 4, quota_bytes=10**9)
    sizes = [s.get(f"seq-{i:02d}").bytes for i in range(4)]
    fat = _labels(s, "seq-00", 400)  # pseudo-labels bigger than a sequence
    assert fat.bytes == (s.root / fat.file).stat().st_size > sizes[0]
    pack = sizes[0]
    (s.packs_dir / "p1").mkdir(parents=True)
    (s.packs_dir / "p1" / "segmenter.onnx").write_bytes(b"\0" * pack)
    u = s.usage()
    assert (u.bytes, u.label_bytes, u.pack_bytes) == (sum(sizes), fat.bytes, pack)
    assert u.held_bytes == sum(sizes) + fat.bytes + pack
    assert u.bookkeeping_bytes >= (s.root / "catalog.sqlite").stat().st_size > 0  # outside the quota
    s.quota_bytes = sum(sizes)  # the sequence files alone fit; with the labels and the pack they do not
    report = enforce(s)
    assert report.evicted == ["seq-00"] and report.freed_bytes == sizes[0] + fat.bytes
    assert not (s.root / fat.file).exists() and s.usage().held_bytes == sum(sizes[1:]) + pack <= s.quota_bytes
    assert_consistent(s)
    s.quota_bytes = sizes[1] + pack - 1  # one pinned sequence and the pack file do not fit
    with pytest.raises(PinRefused, match=f"pinned data {sizes[1]} B and pack files {pack} B exceed"):
        s.pin("seq-01", "replay", "b1")
    assert "pins_exceed_quota" in s.usage().alarms and not s.catalog.pins("seq-01")
    s.quota_bytes = pack - 1  # the pack file alone is over it, and not retention's to free: every drive goes
    report = enforce(s)
    assert report.evicted == ["seq-01", "seq-02", "seq-03"] and f"{pack} B pack files" in report.alarm
