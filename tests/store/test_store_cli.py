import json

import pytest

from edge_omen.cli import main
from edge_omen.errors import EXIT_BAD_INPUT, EXIT_NO_INPUT, EXIT_RESOURCE
from edge_omen.store.store import Store

from store_helpers import damage_page, record


@pytest.fixture
def root(tmp_path):
    s = Store(tmp_path / "st", quota_bytes=10**9)
    for i in range(3):
        record(s, f"seq-{i}", i, keyframes=2)
    s.close()
    return tmp_path / "st"


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, (json.loads(out) if "--json" in argv and out else out), err


def test_ls_show_pin_unpin(root, capsys):
    code, rows, _ = run(capsys, "store", "--root", str(root), "ls", "--json")
    assert code == 0 and [r["id"] for r in rows] == ["seq-0", "seq-1", "seq-2"]
    assert rows[0]["classes"] == {"car": 4, "pedestrian": 2} and rows[0]["pins"] == []
    assert run(capsys, "store", "--root", str(root), "pin", "seq-1", "--reason", "replay", "--ref", "b1")[0] == 0
    _, rows, _ = run(capsys, "store", "--root", str(root), "ls", "--pinned", "--json")
    assert [(r["id"], r["pins"]) for r in rows] == [("seq-1", ["replay:b1"])]
    _, shown, _ = run(capsys, "store", "--root", str(root), "show", "seq-1", "--json")
    assert shown["pins"][0]["reason"] == "replay" and shown["path"].endswith("sequences/seq-1.mcap")
    _, res, _ = run(capsys, "store", "--root", str(root), "unpin", "seq-1", "--json")
    assert res == {"sequence": "seq-1", "removed": 1}
    _, rows, _ = run(capsys, "store", "--root", str(root), "ls", "--class", "car", "--source", "sim", "--json")
    assert len(rows) == 3
    _, rows, _ = run(capsys, "store", "--root", str(root), "ls", "--class", "bus", "--json")
    assert rows == []


def test_du_gc_and_verify(root, capsys):
    _, du, _ = run(capsys, "store", "--root", str(root), "du", "--json")
    assert du["sequences"] == 3 and du["by_source"]["sim"]["sequences"] == 3 and du["alarms"] == {}
    one = du["bytes"] // 3
    _, gc, _ = run(capsys, "--set", f"store.quota_bytes={one + one // 2}", "store", "--root", str(root), "gc", "--json")
    assert gc["evicted"] == ["seq-0", "seq-1"] and gc["alarm"] is None
    (root / "sequences" / "seq-2.mcap").write_bytes(b"\x89MCAP0\r\nbroken")
    code, ver, _ = run(capsys, "store", "--root", str(root), "verify", "--json")
    assert code == EXIT_BAD_INPUT and ver["bad"][0]["sequence_id"] == "seq-2"


def test_errors_are_one_line(root, tmp_path, capsys):
    code, _, err = run(capsys, "store", "--root", str(tmp_path / "nowhere"), "ls")
    assert code == EXIT_NO_INPUT and err.startswith("edge-omen: error: store not found") and err.count("\n") == 1
    code, _, err = run(capsys, "store", "--root", str(root), "show", "nope")
    assert code == EXIT_NO_INPUT and "sequence not found: nope" in err
    code, _, err = run(capsys, "--set", "store.quota_bytes=10", "store", "--root", str(root), "pin", "seq-0")
    assert code == EXIT_RESOURCE and "exceed the quota" in err


@pytest.mark.parametrize("damage", ["empty", "foreign"])
def test_a_catalog_that_holds_no_catalog_is_refused_not_taken_for_an_empty_store(root, capsys, damage):
    """A 0-byte catalog.sqlite (or another SQLite file) beside sequence files: inspection must not read
    it as an empty, healthy store and write a fresh schema over it; `recover` keeps it, rebuilds from the files."""
    import sqlite3

    cat = root / "catalog.sqlite"
    cat.unlink()
    if damage == "empty":
        cat.write_bytes(b"")
    else:
        with sqlite3.connect(cat) as conn:
            conn.execute("CREATE TABLE notes (x)")
    before = cat.read_bytes()
    for argv in (["ls"], ["verify"], ["du"]):
        code, _, err = run(capsys, "store", "--root", str(root), *argv)
        assert code == EXIT_BAD_INPUT and f"store catalog {cat} is" in err and "beside 3 sequence files" in err
        assert "store --root" in err and "recover" in err and "Traceback" not in err
    assert cat.read_bytes() == before  # untouched
    code, rep, _ = run(capsys, "store", "--root", str(root), "recover", "--json")
    assert code == 0 and sorted(rep["adopted"]) == ["seq-0", "seq-1", "seq-2"]
    kept = list((root / "quarantine").glob("catalog.sqlite.damaged-*"))
    assert len(kept) == 1 and kept[0].read_bytes() == before
    code, rows, _ = run(capsys, "store", "--root", str(root), "ls", "--json")
    assert code == 0 and [r["id"] for r in rows] == ["seq-0", "seq-1", "seq-2"]


@pytest.mark.parametrize("damage", ["not_sqlite", "bad_page"])
def test_a_damaged_catalog_is_named_and_recover_rebuilds_it(root, capsys, damage):
    """SQLite finds the file bad (not a database, or a page that fails its check): every command says
    so in one line with the way out, and `recover` moves it aside and rebuilds, pins from the mirror."""
    with Store(root, quota_bytes=10**9) as s:
        s.pin("seq-1", "validation", "base-v1")
    damage_page(root / "catalog.sqlite", 1 if damage == "not_sqlite" else 4)  # the header, or the sequences table's root
    for argv in (["ls"], ["du"], ["show", "seq-0"]):
        code, _, err = run(capsys, "store", "--root", str(root), *argv)
        assert code == EXIT_BAD_INPUT and ("damaged" in err or "unreadable" in err), err
        assert "store recover" in err and "Traceback" not in err and err.count("\n") == 1, err
    code, rep, _ = run(capsys, "store", "--root", str(root), "recover", "--json")
    assert code == 0 and sorted(rep["adopted"]) == ["seq-0", "seq-1", "seq-2"] and rep["pins_restored"] == 1
    assert rep["quarantined"][0]["file"].startswith("catalog.sqlite.damaged-")
    code, rows, _ = run(capsys, "store", "--root", str(root), "ls", "--pinned", "--json")
    assert [(r["id"], r["pins"]) for r in rows] == [("seq-1", ["validation:base-v1"])]


def test_an_empty_catalog_with_nothing_beside_it_starts_a_new_store(tmp_path):
    """A crash as the store was first made leaves a 0-byte catalog and no data: nothing to lose, no refusal."""
    (tmp_path / "st" / "sequences").mkdir(parents=True)
    (tmp_path / "st" / "catalog.sqlite").write_bytes(b"")
    with Store(tmp_path / "st", quota_bytes=10**9) as s:
        record(s, "seq-0")
        assert [r.id for r in s.catalog.sequences()] == ["seq-0"]
    assert len(list((tmp_path / "st" / "quarantine").glob("catalog.sqlite.damaged-*"))) == 1


def test_recover_does_not_turn_a_mistyped_folder_or_a_file_into_a_store(tmp_path, capsys):
    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "readme.txt").write_text("mine")
    code, _, err = run(capsys, "store", "--root", str(folder), "recover")
    assert code == EXIT_BAD_INPUT and f"{folder} is not a store" in err and sorted(p.name for p in folder.iterdir()) == ["readme.txt"]
    code, _, err = run(capsys, "store", "--root", str(folder / "readme.txt"), "recover")
    assert code == 73 and "is a file, not a folder" in err
    code, _, _ = run(capsys, "store", "--root", str(tmp_path / "new"), "recover")  # a new folder: a new, empty store
    assert code == 0 and (tmp_path / "new" / "catalog.sqlite").exists()


def test_verify_checks_the_catalog_s_own_pages(root, capsys):
    """A damaged index page: listing never reads it, so only SQLite's check finds it, and says what to do."""
    import sqlite3

    cat = root / "catalog.sqlite"
    with sqlite3.connect(cat) as db:
        db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        page = db.execute("SELECT rootpage FROM sqlite_master WHERE name = 'sequences_by_source'").fetchone()[0]
    damage_page(cat, page)
    assert run(capsys, "store", "--root", str(root), "ls")[0] == 0
    code, got, _ = run(capsys, "store", "--root", str(root), "verify", "--json")
    assert code == EXIT_BAD_INPUT and got["bad"] == [] and got["catalog"].startswith("is damaged")
    assert "store recover" in got["catalog"]
