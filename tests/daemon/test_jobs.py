"""A finished job takes with it what only its step needed: the pack's pins, its files but the newest
segmenter, its work directory (a failed one's stays until the next job fails), so a vehicle that takes
many packs keeps none of them."""

import json

from edge_omen.daemon.jobs import Jobs
from edge_omen.packs.files import pack_dir
from edge_omen.store import mirror
from edge_omen.store.store import Store
from store_helpers import record


def _pack(store: Store, pack_id: str, queued_ns: int) -> None:
    files = [{"role": "segmenter", "path": "segmenter/segmenter.onnx"}]
    store.catalog.db.execute("INSERT INTO packs (pack_id, issuer, version, kind, state, classes, manifest, "
                             "file_sha256, received_ns, queued_ns) VALUES (?, 'k', 2, 'class', 'queued', '[]', "
                             "?, '', 0, ?)", (pack_id, json.dumps({"files": files}), queued_ns))


def _vehicle(tmp_path):
    store = Store(tmp_path / "store", quota_bytes=10**9)
    for i, seq in enumerate(("a", "b", "c", "d")):
        record(store, seq, i)
    for seq, reason, ref in (("a", "pack", "p1"), ("b", "pack", "p1"), ("b", "replay", "v0002"),
                             ("c", "pack", "p2"), ("d", "validation", "p1")):
        store.pin(seq, reason, ref)
    for n, p in enumerate(("p1", "p2")):
        _pack(store, p, n)
        (pack_dir(store, p) / "masks").mkdir(parents=True)
        (pack_dir(store, p) / "masks" / "x.npz").write_bytes(b"masks")
        (pack_dir(store, p) / "segmenter.onnx").write_bytes(b"onnx")
    return store, Jobs(store, tmp_path / "jobs")


def _work(job) -> None:
    from pathlib import Path

    (Path(job.workdir) / "step").mkdir(parents=True)
    (Path(job.workdir) / "step" / "stage1.pt").write_bytes(b"checkpoint")


def test_a_done_job_releases_its_packs_pins_masks_and_work_directory(tmp_path):
    store, jobs = _vehicle(tmp_path)
    with store:
        j1, j2 = jobs.create("p1"), jobs.create("p2")
        _work(j1), _work(j2)
        jobs.finish(j1.id, "done", {"ok": True}, model="v0002")
        left = {(p.sequence_id, p.reason, p.ref) for p in store.catalog.pins()}
        # a and b are ordinary data now, but b is in the new buffer and d validates every later step
        assert left == {("b", "replay", "v0002"), ("c", "pack", "p2"), ("d", "validation", "p1")}
        assert store.usage().pinned_bytes == sum(store.get(s).bytes for s in "bcd")
        assert {(p.sequence_id, p.reason) for p in mirror.read(store.root / mirror.MIRROR_NAME).pins} == \
            {(s, r) for s, r, _ in left}
        assert not pack_dir(store, "p1").exists()  # its masks, and a segmenter p2 has a newer one of
        assert (pack_dir(store, "p2") / "masks" / "x.npz").exists()  # the other pack's step has not run
        assert not (tmp_path / "jobs" / "job-1").exists() and (tmp_path / "jobs" / "job-2" / "step").exists()
        assert store.catalog.db.execute("SELECT state FROM packs WHERE pack_id = 'p1'").fetchone()[0] == "done"
        assert jobs.get(j1.id).state == "done" and jobs.get(j1.id).model == "v0002"
        jobs.finish(j2.id, "done", {})
        assert [p.name for p in pack_dir(store, "p2").iterdir()] == ["segmenter.onnx"]  # the newest: steps use it


def test_a_failed_jobs_work_directory_stays_until_another_job_fails(tmp_path):
    store, jobs = _vehicle(tmp_path)
    with store:
        j1, j2 = jobs.create("p1"), jobs.create("p2")
        _work(j1), _work(j2)
        jobs.finish(j1.id, "failed", {"reason": "gate: no"})
        assert (tmp_path / "jobs" / "job-1" / "step" / "stage1.pt").exists()  # for an engineer to look at
        assert not store.catalog.pins(reason="pack", ref="p1")  # its data is no longer held for it
        jobs.cancel(j2.id, "operator")
        assert (tmp_path / "jobs" / "job-1").exists() and not (tmp_path / "jobs" / "job-2").exists()
        j3 = jobs.create("p1")
        _work(j3)
        jobs.finish(j3.id, "failed", {"reason": "trial: no"})
        assert not (tmp_path / "jobs" / "job-1").exists() and (tmp_path / "jobs" / "job-3" / "step").exists()


def test_releasing_pack_pins_clears_the_alarm_once_the_pins_fit(tmp_path):
    store, jobs = _vehicle(tmp_path)
    with store:
        kept = len(b"onnx")  # the newest segmenter stays in packs/, held within the quota too
        store.quota_bytes = store.get("b").bytes + store.get("d").bytes + kept  # what stays pinned
        with store.catalog.transaction():
            store.catalog.raise_alarm("pins_exceed_quota", "pinning e would exceed the quota", 0)
        jobs.finish(jobs.create("p2").id, "done", {})
        assert "pins_exceed_quota" in store.catalog.alarms()  # a is still pinned for p1
        jobs.finish(jobs.create("p1").id, "done", {})
        assert "pins_exceed_quota" not in store.catalog.alarms()


def test_finished_jobs_outlive_a_lost_catalog_and_new_ids_go_on_after_them(tmp_path):
    """The history of steps (what each gate decided, which model it made) is mirrored with the packs; a
    job still running when the catalog went is not restored (its pack is queued again) and the next job
    does not take a restored job's id."""
    from edge_omen.store.reconcile import reconcile
    from store_helpers import lose_catalog

    store, jobs = _vehicle(tmp_path)
    with store:
        j1, j2 = jobs.create("p1"), jobs.create("p2")
        jobs.start(j1.id, pid=4242)
        jobs.finish(j2.id, "done", {"gate": {"passed": True}}, model="v0002")
        before = jobs.get(j2.id)
    lose_catalog(store.root)
    with Store(store.root, quota_bytes=10**9) as again:
        reconcile(again)
        jobs = Jobs(again, tmp_path / "jobs")
        assert jobs.all() == [before]
        packs = dict(again.catalog.db.execute("SELECT pack_id, state FROM packs").fetchall())
        assert packs == {"p1": "queued", "p2": "done"}
        assert jobs.create("p1").id == j2.id + 1  # not j1's id 1: ids stay in the order jobs were made
        assert mirror.disagreement(again.catalog) is None
