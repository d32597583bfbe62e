import math

import pytest

from edge_omen.errors import BadInput, InputMissing
from edge_omen.sequence.records import Box3D
from edge_omen.sequence.sample import write_sample_sequence
from edge_omen.store.labels import Label, LabelSet
from edge_omen.store.store import PinRefused, Store, file_sha256
from edge_omen.store.verify import verify

from store_helpers import assert_consistent, record


def test_recorded_sequence_is_catalogued_with_what_it_holds(store):
    path = record(store, "drive-1", keyframes=4)
    row = store.get("drive-1")
    assert row.state == "complete" and row.integrity == "ok"
    assert row.bytes == path.stat().st_size and row.content_sha256 == file_sha256(path)
    assert row.keyframes == 4 and row.classes == {"car": 8, "pedestrian": 4}
    assert row.cameras == ("CAM_FRONT", "CAM_BACK") and row.annotated_classes == ("car", "pedestrian")
    assert store.find_by_hash(row.content_sha256).id == "drive-1"
    assert_consistent(store)


def test_add_file_copies_and_is_idempotent(store, tmp_path):
    src = write_sample_sequence(tmp_path / "pack-seq.mcap", keyframes=2)
    a = store.add_file(src, source="pack")
    b = store.add_file(src, source="pack")
    assert a == b and a.source == "pack" and src.exists()
    (tmp_path / "x").mkdir()
    other = write_sample_sequence(tmp_path / "x" / "pack-seq.mcap", keyframes=3)
    with pytest.raises(BadInput, match="already in the store with different content"):
        store.add_file(other)
    assert_consistent(store)


def test_add_file_refuses_torn_files(store, tmp_path):
    src = write_sample_sequence(tmp_path / "t.mcap", keyframes=6)
    src.write_bytes(src.read_bytes()[:-100])
    with pytest.raises(BadInput, match="is torn"):
        store.add_file(src)
    with pytest.raises(InputMissing):
        store.add_file(tmp_path / "none.mcap")


def test_pins_and_the_quota(tmp_path):
    s = Store(tmp_path / "s", quota_bytes=10**9)
    record(s, "a", 0)
    record(s, "b", 1)
    size = s.get("a").bytes
    s.quota_bytes = int(size * 1.5)
    s.pin("a", "replay", "buffer-1")
    s.pin("a", "validation")  # a second pin on the same sequence costs nothing
    with pytest.raises(PinRefused, match="would make pinned data"):
        s.pin("b", "operator")
    assert "pins_exceed_quota" in s.usage().alarms
    assert [p.reason for p in s.catalog.pins("a")] == ["replay", "validation"]
    assert s.unpin("a", "replay") == 1
    with pytest.raises(BadInput, match="is pinned"):
        s.delete("a")
    with pytest.raises(BadInput, match="pin reason"):
        s.pin("a", "because")


def test_label_sets_are_versioned_files_beside_the_sequence(store):
    record(store, "d", keyframes=2)
    t = store.get("d").start_ns
    box = Box3D(7, "car", (5.0, 1.0, 0.8), (4.0, 1.8, 1.5), 0.3, (1.0, 0.0), 1.0, 0.0)
    ls = LabelSet("d", "pseudo", ("car",), {"kind": "pseudo", "theta": 0.3}, {t: (Label(box, score=0.8),)})
    r1 = store.write_label_set(ls)
    r2 = store.write_label_set(ls)
    assert (r1.version, r2.version) == (1, 2) and r2.file == "labels/d/pseudo.v2.json"
    back = store.read_label_set(store.latest_label_set("d", "pseudo"))
    assert back.keyframes == ls.keyframes and back.version == 2 and back.producer == {"kind": "pseudo", "theta": 0.3}
    bad = LabelSet("d", "pseudo", ("car",), {}, {t: (Label(Box3D(1, "car", (math.nan, 0, 0), (1, 1, 1), 0.0)),)})
    with pytest.raises(BadInput, match="non-finite"):
        store.write_label_set(bad)
    wrong = LabelSet("d", "pseudo", ("car",), {}, {t: (Label(Box3D(1, "bus", (0, 0, 0), (1, 1, 1), 0.0)),)})
    with pytest.raises(BadInput, match="not among the set's classes"):
        store.write_label_set(wrong)
    assert store.delete("d") > 0
    assert store.label_sets() == [] and not (store.labels_dir / "d").exists()
    assert_consistent(store)


def test_verify_finds_flipped_bytes_and_missing_files(store):
    p1 = record(store, "a", 0)
    p2 = record(store, "b", 1)
    record(store, "c", 2)
    data = bytearray(p1.read_bytes())
    data[len(data) // 2] ^= 0x40
    p1.write_bytes(bytes(data))
    p2.unlink()
    verdicts = {v.sequence_id: v for v in verify(store)}
    assert not verdicts["a"].ok and "hash differs" in verdicts["a"].problem
    assert not verdicts["b"].ok and verdicts["b"].problem.startswith("file missing")
    assert verdicts["c"].ok
    assert (store.get("a").integrity, store.get("b").integrity, store.get("c").integrity) == ("corrupt", "missing", "ok")


def test_verify_checks_label_sets_apart_from_their_sequence(store):
    record(store, "e", keyframes=2)
    t = store.get("e").start_ns
    box = Box3D(7, "car", (5.0, 1.0, 0.8), (4.0, 1.8, 1.5), 0.3, (1.0, 0.0), 1.0, 0.0)
    good = store.write_label_set(LabelSet("e", "pseudo", ("car",), {}, {t: (Label(box, score=0.8),)}))
    nan = store.write_label_set(LabelSet("e", "pack", ("car",), {}, {t: (Label(box),)}))
    gone = store.write_label_set(LabelSet("e", "other", ("car",), {}, {t: (Label(box),)}))
    path = store.root / nan.file
    path.write_text(path.read_text().replace("5.0", "NaN"))  # damaged on disk, below the writer's checks
    (store.root / gone.file).unlink()
    verdicts = {v.label_set: v for v in verify(store, ["e"])}
    assert verdicts[None].ok and store.get("e").integrity == "ok"  # the sequence itself is fine
    assert verdicts[good.file].ok
    assert not verdicts[nan.file].ok and "non-finite" in verdicts[nan.file].problem
    assert not verdicts[gone.file].ok and "missing" in verdicts[gone.file].problem


def test_ids_must_be_safe_file_names(store):
    for bad in ("../x", "a/b", ".hidden", "", "x" * 200):
        with pytest.raises(BadInput, match="not a safe name"):
            store.begin(bad, start_ns=0, source="drive", cameras=("CAM_FRONT",))


def test_catalog_from_a_newer_build_is_refused(tmp_path):
    s = Store(tmp_path / "s", quota_bytes=1)
    s.catalog.db.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    s.close()
    from edge_omen.errors import UnsupportedVersion

    with pytest.raises(UnsupportedVersion, match="schema version 99"):
        Store(tmp_path / "s", quota_bytes=1)


def test_a_catalog_from_an_older_build_is_migrated_in_place(tmp_path):
    """A vehicle upgraded from a build whose catalog had schema 3: its rows stay, the new column comes."""
    import sqlite3

    from edge_omen.store.catalog import _migrations, _statements

    (tmp_path / "s").mkdir()
    with sqlite3.connect(tmp_path / "s" / "catalog.sqlite") as db:
        db.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        for script in _migrations()[:3]:
            for stmt in _statements(script):
                db.execute(stmt)
        db.execute("INSERT INTO meta VALUES ('schema_version', '3')")
        db.execute("INSERT INTO packs (pack_id, issuer, version, kind, state, classes, manifest, file_sha256, "
                   "received_ns) VALUES ('p', 'k', 1, 'class', 'running', '[]', '{}', '', 0)")
        db.execute("INSERT INTO jobs (pack_id, state, attempts, workdir, created_ns, updated_ns) "
                   "VALUES ('p', 'preempted', 2, 'w', 0, 0)")
    with Store(tmp_path / "s", quota_bytes=1) as s:
        assert s.catalog.schema_version == len(_migrations()) == 5
        row = dict(s.catalog.db.execute("SELECT * FROM jobs").fetchone())
        assert row["state"] == "preempted" and row["attempts"] == 2 and row["crashes"] == 0


def test_label_sets_of_a_schema_4_catalog_are_measured_at_start_up(tmp_path):
    """Schema 5 made the quota count label sets: a catalog from before it has their rows without sizes,
    and reconciliation (the daemon's and recorder's start-up) measures the files."""
    from edge_omen.store.reconcile import reconcile

    with Store(tmp_path / "s", quota_bytes=10**9) as s:
        record(s, "a", keyframes=2)
        box = Box3D(7, "car", (5.0, 1.0, 0.8), (4.0, 1.8, 1.5), 0.3, (1.0, 0.0), 1.0, 0.0)
        row = s.write_label_set(LabelSet("a", "pseudo", ("car",), {}, {s.get("a").start_ns: (Label(box),)}))
        s.catalog.db.execute("ALTER TABLE label_sets DROP COLUMN bytes")
        s.catalog.db.execute("UPDATE meta SET value = '4' WHERE key = 'schema_version'")
    with Store(tmp_path / "s", quota_bytes=10**9) as s:
        assert s.catalog.schema_version == 5 and s.label_sets()[0].bytes is None and s.usage().label_bytes == 0
        reconcile(s)
        assert s.label_sets()[0].bytes == row.bytes == (s.root / row.file).stat().st_size
        assert s.usage().label_bytes == row.bytes
        assert_consistent(s)


def test_garbage_catalog_is_a_named_error(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "catalog.sqlite").write_bytes(b"not a database" * 100)
    with pytest.raises(BadInput, match="catalog .* is unreadable"):
        Store(tmp_path / "s", quota_bytes=1)


def test_catalog_contract_matches_the_migrations(store):
    from pathlib import Path

    doc = (Path(__file__).parents[2] / "storage" / "catalog.md").read_text()
    table = doc.split("<!-- tables:", 1)[1].split("\n\n", 1)[0]
    documented = {}
    for line in table.splitlines():
        if line.startswith("| `"):
            cells = [c.strip() for c in line.split("|")[1:3]]
            documented[cells[0].strip("`")] = [c.strip() for c in cells[1].split(",")]
    actual = {name: [r[1] for r in store.catalog.db.execute(f"PRAGMA table_info({name})")] for name in documented}
    assert documented == actual
    tables = {r[0] for r in store.catalog.db.execute("SELECT name FROM sqlite_master WHERE type = 'table' "
                                                     "AND name NOT LIKE 'sqlite_%'")}
    assert tables == set(documented) | {"meta"}
