import shutil

from edge_omen import durable
from edge_omen.sequence.sample import write_sample_sequence
from edge_omen.store.reconcile import reconcile
from edge_omen.store.store import Store

from store_helpers import assert_consistent, record


def test_start_up_adopts_recovers_marks_and_quarantines(tmp_path):
    s = Store(tmp_path / "s", quota_bytes=10**9)
    record(s, "kept", 0)
    record(s, "gone", 1)
    (s.sequences_dir / "gone.mcap").unlink()
    write_sample_sequence(s.sequences_dir / "stray.mcap", keyframes=2)  # complete, but never catalogued
    torn = write_sample_sequence(tmp_path / "torn.mcap", keyframes=8)
    (s.sequences_dir / "torn.mcap.part").write_bytes(torn.read_bytes()[: torn.stat().st_size // 2])
    (s.sequences_dir / "junk.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    (s.sequences_dir / ".half.mcap.tmp").write_bytes(b"x")
    s.begin("never-written", start_ns=0, source="drive", cameras=("CAM_FRONT",))
    report = reconcile(s)
    assert sorted(report.adopted) == ["stray", "torn"] and report.missing == ["gone"]
    assert report.recovered == [{"id": "torn", "keyframes": report.recovered[0]["keyframes"], "lost": True}]
    assert 0 < report.recovered[0]["keyframes"] < 8
    assert report.quarantined[0]["file"] == "junk.mcap" and report.dropped_open == ["never-written"]
    assert report.temp_files_removed == 1
    assert s.get("torn").integrity == "recovered" and "recovered from a torn recording" in s.get("torn").integrity_note
    assert (s.quarantine_dir / "junk.mcap").exists() and (s.quarantine_dir / "junk.mcap.reason.txt").exists()
    assert not reconcile(s).changed  # a second pass finds nothing to do


def test_interrupted_recording_is_completed_from_its_part_file(tmp_path):
    s = Store(tmp_path / "s", quota_bytes=10**9)
    path = s.begin("rec", start_ns=0, source="sim", cameras=("CAM_FRONT", "CAM_BACK"))
    full = write_sample_sequence(tmp_path / "rec.mcap", keyframes=10)
    shutil.copy(full, path.with_name("rec.mcap.part"))  # the recorder died before finishing the file
    report = reconcile(s)
    assert report.recovered == [{"id": "rec", "keyframes": 10, "lost": False}]
    row = s.get("rec")
    assert row.state == "complete" and row.integrity == "ok" and row.keyframes == 10
    assert_consistent(s)


def test_journalled_deletion_is_finished(tmp_path):
    s = Store(tmp_path / "s", quota_bytes=10**9)
    record(s, "a", 0)
    with s.catalog.transaction():
        s.catalog.update_sequence("a", state="deleting")  # the process died right after marking it
    assert reconcile(s).finished_deletions == ["a"]
    assert s.catalog.count() == 0 and not any(s.sequences_dir.iterdir())


def test_label_set_written_but_not_catalogued_is_adopted(tmp_path):
    from edge_omen.store.labels import LabelSet, to_json

    s = Store(tmp_path / "s", quota_bytes=10**9)
    record(s, "a", 0)
    (s.labels_dir / "a").mkdir()
    durable.atomic_write_json(s.labels_dir / "a" / "pseudo.v1.json",
                              to_json(LabelSet("a", "pseudo", ("car",), {"kind": "pseudo"}, {}, version=1)))
    durable.atomic_write_json(s.labels_dir / "a" / "orphan.v1.json",
                              to_json(LabelSet("zzz", "orphan", ("car",), {}, {}, version=1)))
    report = reconcile(s)
    assert report.label_sets_adopted == ["labels/a/pseudo.v1.json"]
    assert report.label_sets_dropped == ["labels/a/orphan.v1.json"]
    assert_consistent(s)


def test_rebuilding_a_lost_catalog_reports_each_file_it_reads(tmp_path):
    """Adopting reads and hashes every file (minutes on a full vehicle store): `store recover` shows a bar
    and the recorder's start-up logs from the same count."""
    with Store(tmp_path / "s", quota_bytes=10**9) as s:
        for i in range(3):
            record(s, f"seq-{i}", i, keyframes=2)
    (tmp_path / "s" / "catalog.sqlite").unlink()
    seen = []
    with Store(tmp_path / "s", quota_bytes=10**9) as s:
        rep = reconcile(s, on_adopt=lambda done, total: seen.append((done, total)))
    assert rep.adopted == ["seq-0", "seq-1", "seq-2"] and seen == [(1, 3), (2, 3), (3, 3)]
