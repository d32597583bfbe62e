"""Refused packs are kept for an engineer, but within packs.quarantine_max_packs / _max_bytes: a stream
of garbage in the inbox cannot fill the disk, and the catalog lists exactly what quarantine holds."""

import json

from edge_omen.packs.ingest import process
from edge_omen.packs.keys import TrustStore
from edge_omen.packs.manifest import PackRejected
from edge_omen.packs.quarantine import Quarantine
from edge_omen.store.store import Store


def _push_garbage(inbox, name, size):
    inbox.mkdir(exist_ok=True)
    (inbox / name).write_bytes(b"\x00not a pack" * (size // 11))
    return inbox / name


def _refuse(store, trust, q, path, now):
    try:
        process(path, store, trust, q, now_ns=now)
    except PackRejected as e:
        return e.code
    raise AssertionError("garbage was accepted")


def _held(store):
    return sorted(r[0] for r in store.catalog.db.execute("SELECT file FROM pack_rejections"))


def test_the_oldest_refusals_go_once_more_than_max_packs_are_held(tmp_path):
    (tmp_path / "trust").mkdir()
    q = Quarantine(tmp_path / "q", max_bytes=10**9, max_packs=3)
    with Store(tmp_path / "store", quota_bytes=10**9) as store:
        for i in range(5):
            code = _refuse(store, TrustStore(tmp_path / "trust"), q,
                           _push_garbage(tmp_path / "inbox", f"p{i}.pack", 1100), now=1000 + i)
            assert code == "not_a_pack"  # garbage, not a pack cut short
        assert sorted(p.name for p in (tmp_path / "q").iterdir()) == \
            sorted([f"p{i}.pack" for i in (2, 3, 4)] + [f"p{i}.pack.reason.json" for i in (2, 3, 4)])
        assert _held(store) == [str(tmp_path / "q" / f"p{i}.pack") for i in (2, 3, 4)]
        assert not list((tmp_path / "inbox").iterdir())  # nothing waits to be refused again


def test_the_byte_bound_keeps_the_newest_and_drops_a_pack_too_big_for_it(tmp_path):
    (tmp_path / "trust").mkdir()
    q = Quarantine(tmp_path / "q", max_bytes=25_000, max_packs=100)
    trust = TrustStore(tmp_path / "trust")
    with Store(tmp_path / "store", quota_bytes=10**9) as store:
        for i in range(3):  # 10 kB each: the third pushes the first out
            _refuse(store, trust, q, _push_garbage(tmp_path / "inbox", f"p{i}.pack", 10_000), now=1000 + i)
        assert [p.name for _, p in q.entries()] == ["p1.pack", "p2.pack"]
        assert sum(p.stat().st_size for _, p in q.entries()) <= 25_000
        _refuse(store, trust, q, _push_garbage(tmp_path / "inbox", "huge.pack", 30_000), now=2000)
        assert not (tmp_path / "q" / "huge.pack").exists() and not (tmp_path / "inbox" / "huge.pack").exists()
        reason = json.loads((tmp_path / "q" / "huge.pack.reason.json").read_text())
        assert reason["code"] == "not_a_pack" and reason["bytes"] == 30_000 - 30_000 % 11
        assert "packs.quarantine_max_bytes (25000 B)" in reason["not_kept"]
        assert [p.name for _, p in q.entries()] == ["p1.pack", "p2.pack", "huge.pack"]  # its reason is kept


def test_a_name_refused_before_is_kept_beside_the_earlier_one(tmp_path):
    (tmp_path / "trust").mkdir()
    q = Quarantine(tmp_path / "q")
    trust = TrustStore(tmp_path / "trust")
    with Store(tmp_path / "store", quota_bytes=10**9) as store:
        for now in (1, 2):
            _refuse(store, trust, q, _push_garbage(tmp_path / "inbox", "same.pack", 1100), now=now)
        assert [p.name for _, p in q.entries()] == ["same.pack", "same.pack.1"]
        assert json.loads((tmp_path / "q" / "same.pack.1.reason.json").read_text())["at_ns"] == 2
