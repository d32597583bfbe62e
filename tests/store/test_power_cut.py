"""Power cut at many points of recording, eviction and label-set writes; then restart and check.

The simulated disk (edge_omen.durable.Faults) keeps exactly what a real one would after a power cut:
fsynced data and directory entries whose directory was fsynced. SQLite's own commits are durable
(WAL, synchronous=FULL), so the catalog keeps every committed transaction.
"""

import cv2
import numpy as np
import pytest

from edge_omen import durable
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sequence.records import Box3D, Pose, SequenceMeta
from edge_omen.sequence.sample import sample_cameras
from edge_omen.sequence.writer import SequenceWriter
from edge_omen.store.labels import Label, LabelSet
from edge_omen.store.reconcile import reconcile
from edge_omen.store.retention import enforce
from edge_omen.store.store import Store

from store_helpers import assert_consistent, power_cuts, record

KEYFRAMES = 10
FLUSH_S = 1.0  # two keyframes at 2 Hz


class Probe(durable.Faults):
    """Also remembers how many keyframes were complete at each fsync of the recording."""

    keyframes_done = 0

    def __init__(self, **kw):
        super().__init__(**kw)
        self.synced_at: list[tuple[int, int]] = []

    def after_fsync(self, f):
        super().after_fsync(f)
        self.synced_at.append((self.ops, Probe.keyframes_done))


def _record(store: Store, sequence_id: str) -> None:
    cams = sample_cameras(48, 32)
    ok, jpg = cv2.imencode(".jpg", np.full((32, 48, 3), 80, np.uint8))
    path = store.begin(sequence_id, start_ns=0, source="drive", cameras=tuple(c.name for c in cams))
    meta = SequenceMeta(sequence_id=sequence_id, source="drive", cameras=tuple(c.name for c in cams))
    with SequenceWriter(path, meta, cams, flush_interval_s=FLUSH_S) as w:
        for i in range(KEYFRAMES):
            t = i * 500_000_000
            for c in cams:
                w.write_image(c.name, t, jpg.tobytes())
            w.write_pose(t, Pose.from_xy_yaw(i, 0, 0))
            w.write_keyframe(t, {c.name: t for c in cams}, boxes=[Box3D(1, "car", (5.0, 0, 0.8), (4, 2, 1.5), 0.0)])
            Probe.keyframes_done = i + 1
    store.finish(sequence_id)


def _restart(tmp_path, store: Store) -> Store:
    store.close()
    fresh = Store(store.root, quota_bytes=store.quota_bytes)
    reconcile(fresh)
    assert_consistent(fresh)
    return fresh


def test_power_cut_while_recording(tmp_path):
    probe_store = Store(tmp_path / "probe", quota_bytes=10**9)
    Probe.keyframes_done = 0
    with durable.simulate(Probe()) as probe:
        _record(probe_store, "rec")
    total = probe.ops
    assert total > 20
    for cut in range(1, total + 1):
        root = tmp_path / f"s{cut}"
        store = Store(root, quota_bytes=10**9)
        Probe.keyframes_done = 0
        faults = Probe(cut_at_op=cut)
        with pytest.raises(durable.PowerCut), durable.simulate(faults):
            _record(store, "rec")
            raise durable.PowerCut("after the end")  # the last cut lands after everything finished
        written = Probe.keyframes_done
        # An fsync makes durable what was handed off before it, and the writer cannot get past the next
        # hand-off until that fsync is done: so each fsync keeps at least the keyframes the writer had
        # finished when the fsync before it ran.
        synced = sorted(k for op, k in faults.synced_at if op < cut)
        durable_kfs = synced[-2] if len(synced) >= 2 else 0
        faults.cut()
        store = _restart(tmp_path, store)
        row = store.catalog.sequence("rec")
        got = 0 if row is None else len(list(SequenceReader(store.path_of(row)).keyframes(with_images=False)))
        assert got >= durable_kfs, (cut, got, durable_kfs)
        assert got >= written - 2 * FLUSH_S - 1, (cut, got, written)  # at most one flush interval lost
        store.close()


def test_power_cut_while_evicting(tmp_path):
    def setup(root):
        s = Store(root, quota_bytes=10**9)
        for i in range(5):
            record(s, f"seq-{i}", i, keyframes=2)
        s.pin("seq-1", "replay", "b")
        s.quota_bytes = s.get("seq-0").bytes * 5 // 2
        return s

    s = setup(tmp_path / "first")
    assert enforce(s).evicted == ["seq-0", "seq-2", "seq-3"]
    s.close()
    for cut, s in power_cuts(tmp_path, setup, enforce):
        s = _restart(tmp_path, s)
        left = sorted(r.id for r in s.catalog.sequences())
        assert "seq-1" in left and "seq-4" in left  # pinned and newest are never touched
        enforce(s)
        assert sorted(r.id for r in s.catalog.sequences()) == ["seq-1", "seq-4"]
        s.close()


def test_power_cut_while_writing_a_label_set(tmp_path):
    def setup(root):
        s = Store(root, quota_bytes=10**9)
        record(s, "a", 0, keyframes=2)
        return s

    ls = LabelSet("a", "pseudo", ("car",), {"kind": "pseudo"},
                  {0: (Label(Box3D(3, "car", (1.0, 2.0, 0.5), (4, 2, 1.5), 0.1, weight=0.0), score=0.4),)})
    for cut, s in power_cuts(tmp_path, setup, lambda s: s.write_label_set(ls)):
        s = _restart(tmp_path, s)
        rows = s.label_sets("a", "pseudo")
        assert len(rows) <= 1
        if rows:
            assert s.read_label_set(rows[0]).keyframes == ls.keyframes
        s.close()
