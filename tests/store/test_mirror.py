"""Pins and issuer versions survive a lost or damaged catalog (store/mirror.py)."""

import json
import os

import pytest

from edge_omen.cli import main
from edge_omen.store import mirror
from edge_omen.store.reconcile import reconcile
from edge_omen.store.retention import enforce
from edge_omen.store.store import Store

from store_helpers import assert_consistent, lose_catalog, power_cuts, record


def pins(store):
    return sorted((p.sequence_id, p.reason, p.ref, p.created_ns) for p in store.catalog.pins())


def issuers(store):
    return [tuple(r) for r in store.catalog.db.execute("SELECT * FROM issuers ORDER BY issuer")]


@pytest.fixture
def root(tmp_path):
    with Store(tmp_path / "st", quota_bytes=10**9) as s:
        for i in range(4):
            record(s, f"seq-{i}", i, keyframes=2)
        s.pin("seq-0", "replay", "v3")
        s.pin("seq-2", "validation", "base-v1")
        s.pin("seq-2", "pack", "base-v1")
        s.catalog.db.execute("INSERT INTO issuers VALUES ('fleet', 7, 1234)")
        s.write_mirror()
    return tmp_path / "st"


def recover(capsys, root):
    code = main(["store", "--root", str(root), "recover", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


@pytest.mark.parametrize("how", ["deleted", "empty"])
def test_recover_puts_back_every_pin_and_issuer_version(root, capsys, how):
    with Store(root, quota_bytes=10**9) as s:
        before_pins, before_issuers = pins(s), issuers(s)
    lose_catalog(root, how)
    rep = recover(capsys, root)
    assert sorted(rep["adopted"]) == ["seq-0", "seq-1", "seq-2", "seq-3"]
    assert rep["pins_restored"] == 3 and rep["pins_not_restored"] == [] and rep["issuers_restored"] == ["fleet"]
    with Store(root, quota_bytes=10**9) as s:
        assert pins(s) == before_pins and issuers(s) == before_issuers
        assert not mirror.restore_pending(s.catalog)
        s.quota_bytes = 1  # a tiny quota evicts what was never pinned, and only that
        assert enforce(s).evicted == ["seq-1", "seq-3"]
        assert sorted(r.id for r in s.catalog.sequences()) == ["seq-0", "seq-2"]
        assert_consistent(s)


def test_a_pinned_sequence_lost_with_the_catalog_is_named(root, capsys):
    lose_catalog(root, "deleted")
    os.unlink(root / "sequences" / "seq-0.mcap")
    rep = recover(capsys, root)
    assert rep["pins_restored"] == 2 and rep["pins_not_restored"] == ["seq-0"]
    with Store(root, quota_bytes=10**9) as s:
        assert {p.sequence_id for p in s.catalog.pins()} == {"seq-2"}
        saved = json.loads((root / mirror.MIRROR_NAME).read_text())
        assert {p[0] for p in saved["pins"]} == {"seq-2"}  # the mirror follows the catalog again


def test_a_pin_before_reconciliation_does_not_overwrite_the_mirror(root, tmp_path):
    """A command that opens the store without reconciling it (`pack ingest`) must not mirror the new,
    nearly empty catalog over the pins still waiting to be restored."""
    with Store(tmp_path / "fleet", quota_bytes=10**9) as o:
        brought = record(o, "from-pack", 9, keyframes=2)
    lose_catalog(root, "deleted")
    saved = (root / mirror.MIRROR_NAME).read_bytes()
    with Store(root, quota_bytes=10**9) as s:
        assert issuers(s) == [("fleet", 7, 1234)]  # back at once: an old pack is refused from the first open
        assert mirror.restore_pending(s.catalog) and s.catalog.count() == 0
        s.add_file(brought, source="pack")
        s.pin("from-pack", "pack", "scooter-v8")
        assert (root / mirror.MIRROR_NAME).read_bytes() == saved
    with Store(root, quota_bytes=10**9) as s:  # opened again, still before reconciliation: nothing twice
        assert issuers(s) == [("fleet", 7, 1234)] and mirror.restore_pending(s.catalog)
        assert reconcile(s).pins_restored == 3
        assert sorted({p.sequence_id for p in s.catalog.pins()}) == ["from-pack", "seq-0", "seq-2"]
    saved = json.loads((root / mirror.MIRROR_NAME).read_text())
    assert sorted({p[0] for p in saved["pins"]}) == ["from-pack", "seq-0", "seq-2"]


def test_unpinned_stays_unpinned(root, capsys):
    with Store(root, quota_bytes=10**9) as s:
        assert s.unpin("seq-2") == 2
    lose_catalog(root, "deleted")
    rep = recover(capsys, root)
    assert rep["pins_restored"] == 1
    with Store(root, quota_bytes=10**9) as s:
        assert [p[:3] for p in pins(s)] == [("seq-0", "replay", "v3")]


def test_a_sequence_with_other_content_under_the_same_id_is_not_pinned(root, capsys):
    lose_catalog(root, "deleted")
    os.unlink(root / "sequences" / "seq-0.mcap")
    with Store(root / ".." / "other", quota_bytes=10**9) as o:  # another file that calls itself seq-0
        path = record(o, "seq-0", 9, keyframes=3)
    os.replace(path, root / "sequences" / "seq-0.mcap")
    rep = recover(capsys, root)
    assert "seq-0" in rep["adopted"] and rep["pins_not_restored"] == ["seq-0"]


def test_an_unreadable_mirror_is_kept_aside_and_recovery_goes_on(root, capsys):
    (root / mirror.MIRROR_NAME).write_text('{"format": 1, "pins": [["seq-0", "replay"')
    lose_catalog(root, "deleted")
    rep = recover(capsys, root)
    assert sorted(rep["adopted"]) == ["seq-0", "seq-1", "seq-2", "seq-3"] and rep["pins_restored"] == 0
    assert [q["file"] for q in rep["quarantined"]] == [mirror.MIRROR_NAME]
    assert "catalog mirror" in (root / "quarantine" / f"{mirror.MIRROR_NAME}.reason.txt").read_text()
    assert (root / "quarantine" / mirror.MIRROR_NAME).read_text().startswith('{"format": 1')
    with Store(root, quota_bytes=10**9) as s:
        assert pins(s) == [] and json.loads((root / mirror.MIRROR_NAME).read_text())["pins"] == []


def test_a_store_from_before_the_mirror_gets_one_at_start_up(root):
    os.unlink(root / mirror.MIRROR_NAME)
    with Store(root, quota_bytes=10**9) as s:
        reconcile(s)
        saved = json.loads((root / mirror.MIRROR_NAME).read_text())
        assert sorted(tuple(p) for p in saved["pins"]) == pins(s) and saved["issuers"] == {"fleet": [7, 1234]}


def test_power_cut_while_pinning_then_the_catalog_lost(tmp_path):
    """Cut at every operation of pinning three sequences; after the restart the mirror agrees with the
    catalog, so losing the catalog then loses no pin the catalog had."""
    def setup(root):
        s = Store(root, quota_bytes=10**9)
        for i in range(3):
            record(s, f"seq-{i}", i, keyframes=2)
        return s

    def pin_three(s):
        for i in range(3):
            s.pin(f"seq-{i}", "replay", "v1", mirrored=False)
        s.write_mirror()

    for cut, s in power_cuts(tmp_path, setup, pin_three):
        s.close()
        with Store(s.root, quota_bytes=10**9) as s:
            reconcile(s)
            had = pins(s)
        assert len(had) == 3, cut  # the catalog's commits are durable before the mirror is written
        lose_catalog(s.root, "deleted")
        with Store(s.root, quota_bytes=10**9) as s:
            assert reconcile(s).pins_restored == 3 and pins(s) == had, cut


def test_packs_come_back_and_one_whose_job_was_lost_is_queued_again(root):
    """The packs table says what the vehicle was provisioned with and what waits; a job the catalog lost
    with it cannot resume, so its pack runs again from the start. A half-ingested pack is not mirrored."""
    with Store(root, quota_bytes=10**9) as s:
        for pack_id, state, at in (("base-v1", "done", 1), ("ped-v2", "running", 2), ("bus-v3", "queued", 3),
                                   ("half-v4", "ingesting", 4)):
            s.catalog.db.execute(
                "INSERT INTO packs (pack_id, issuer, version, kind, state, classes, manifest, file_sha256, "
                "received_ns, queued_ns) VALUES (?, 'fleet', ?, 'class', ?, '[\"car\"]', '{}', 'h', ?, ?)",
                (pack_id, at, state, at, at))
        s.write_mirror()
    lose_catalog(root, "deleted")
    with Store(root, quota_bytes=10**9) as s:
        got = s.catalog.db.execute("SELECT pack_id, state, queued_ns FROM packs ORDER BY received_ns").fetchall()
        assert [tuple(r) for r in got] == [("base-v1", "done", 1), ("ped-v2", "queued", 2), ("bus-v3", "queued", 3)]
        assert reconcile(s).packs_restored == ["base-v1", "ped-v2", "bus-v3"]


def test_verify_says_whether_the_mirror_agrees(root, capsys):
    with Store(root, quota_bytes=10**9) as s:
        s.pin("seq-3", "operator", mirrored=False)  # as a batch does before its one write
    code = main(["store", "--root", str(root), "verify", "--json"])
    got = json.loads(capsys.readouterr().out)
    assert code == 65 and got["catalog"] == "ok" and got["bad"] == []  # a rebuild now would lose seq-3's pin
    assert got["mirror"].startswith("stale: pins 3 here, 4 in the catalog") and "store recover" in got["mirror"]
    assert main(["store", "--root", str(root), "recover"]) == 0
    capsys.readouterr()
    assert main(["store", "--root", str(root), "verify", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["mirror"] == "agrees with the catalog"
    (root / mirror.MIRROR_NAME).write_text("{garbage")
    assert main(["store", "--root", str(root), "verify", "--json"]) == 65
    assert "store recover` moves it aside" in json.loads(capsys.readouterr().out)["mirror"]
