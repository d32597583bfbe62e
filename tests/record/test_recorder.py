
import threading

import cv2
import numpy as np
import pytest

from edge_omen import durable
from edge_omen.record.keyframes import KeyframeSelector, interpolate
from edge_omen.record.recorder import Recorder, RecorderSettings
from edge_omen.record.samples import CameraFrame, PoseSample
from edge_omen.sequence import format as fmt
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sequence.records import CanFrame, Pose
from edge_omen.sequence.sample import sample_cameras
from edge_omen.store.store import Store
from store_helpers import FakeDisk

T0 = 1_800_000_000_000_000_000
CAMS = sample_cameras(32, 24)
JPG = cv2.imencode(".jpg", np.zeros((24, 32, 3), np.uint8))[1].tobytes()


def drive(rec: Recorder, seconds: float, fps=12.0, can_hz=100.0, pose_hz=50.0, jitter_ns=3_000_000, seed=0,
          start=T0):
    """Feed a recorder as a real rig would: free-running cameras with jitter, CAN, pose."""
    rng = np.random.default_rng(seed)
    events = []
    for ci, cam in enumerate(CAMS):
        for k in range(int(seconds * fps)):
            t = start + int(k * 1e9 / fps) + ci * 7_000_000 + int(rng.integers(0, jitter_ns))
            events.append((t, "frame", CameraFrame(cam.name, t, JPG)))
    for k in range(int(seconds * can_hz)):
        t = start + int(k * 1e9 / can_hz)
        events.append((t, "can", CanFrame(t, 0x100 + k % 7, bytes([k % 256, 1, 2]), is_fd=k % 5 == 0,
                                           bitrate_switch=k % 5 == 0, channel="can0")))
    for k in range(int(seconds * pose_hz) + 1):
        t = start + int(k * 1e9 / pose_hz)
        events.append((t, "pose", PoseSample(t, Pose.from_xy_yaw(k * 0.1, 0.0, 0.0), "odometry")))
    events.sort(key=lambda e: e[0])
    sent = {"can": []}
    for t, kind, item in events:
        if kind == "frame":
            rec.submit_frame(item)
        elif kind == "can":
            rec.submit_can(item)
            sent["can"].append(item)
        else:
            rec.submit_pose(item)
        rec.step()
    return sent


def test_keyframes_pick_the_nearest_frame_of_every_camera_and_interpolate_the_pose(tmp_path):
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=20.0, pose_source="odometry"))
    sent = drive(rec, 45.0)
    rec.close()
    rows = store.catalog.sequences()
    assert [r.keyframes for r in rows][:2] == [40, 40] and len(rows) == 3
    assert rec.stats.frames_dropped == 0 and rec.stats.can_dropped == 0
    can_back = []
    for row in rows:
        r = SequenceReader(store.path_of(row))
        for kf in r.keyframes():
            for cam, t in kf.image_times_ns.items():
                assert abs(t - kf.timestamp_ns) <= 1e9 / 12 / 2 + 3e6 + 7e6 * 2  # nearest of a 12 Hz stream
            # odometry moved 0.1 m per 20 ms sample: the pose at the tick is interpolated between samples
            expected_x = (kf.timestamp_ns - T0) / 20e6 * 0.1
            assert kf.ego_pose.translation[0] == pytest.approx(expected_x, abs=1e-6)
        can_back += [fmt.decode_can(m.data) for m in r.messages({"/can"})]
    assert can_back == sent["can"]  # every CAN frame, exactly, in order, across the sequence split


def test_only_keyframe_images_are_written_at_the_default_rate(tmp_path):
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=10.0))
    drive(rec, 10.0)
    rec.close()
    row = store.catalog.sequences()[0]
    images = sum(1 for _ in SequenceReader(store.path_of(row)).messages({"/camera/CAM_FRONT/image"}))
    assert images == row.keyframes == 20


def test_higher_frame_rate_writes_frames_between_keyframes(tmp_path):
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=10.0, frame_hz=6.0))
    drive(rec, 10.0)
    rec.close()
    row = store.catalog.sequences()[0]
    images = sum(1 for _ in SequenceReader(store.path_of(row)).messages({"/camera/CAM_FRONT/image"}))
    assert 55 <= images <= 61 and row.keyframes >= 19
    assert len(list(SequenceReader(store.path_of(row)).keyframes())) == row.keyframes


def test_a_gap_in_camera_frames_starts_a_new_sequence(tmp_path):
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=60.0))
    drive(rec, 5.0)
    drive(rec, 5.0, start=T0 + 10 * 10**9, seed=1)
    rec.close()
    assert len(store.catalog.sequences()) == 2


def test_full_camera_queue_drops_frames_before_can(tmp_path):
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(camera_queue_frames=8, can_queue_frames=1000))
    for k in range(50):  # the writer is stalled: nobody calls step()
        rec.submit_frame(CameraFrame("CAM_FRONT", T0 + k, JPG))
        rec.submit_can(CanFrame(T0 + k, 1, b"\x00"))
    assert (rec.stats.frames_dropped, rec.stats.can_dropped) == (42, 0)
    rec.close()


def test_full_can_queue_drops_and_counts_the_rest_is_written_in_order(tmp_path):
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(can_queue_frames=1000))
    sent = [rec.submit_can(CanFrame(T0 + k, k % 2048, k.to_bytes(2, "little"))) for k in range(1005)]
    assert sent == [True] * 1000 + [False] * 5
    assert (rec.stats.can_in, rec.stats.can_dropped) == (1000, 5)
    assert rec.step() and not rec.step()  # the first step takes them all, the second finds nothing
    rec.close()
    (row,) = store.catalog.sequences()
    back = [fmt.decode_can(m.data) for m in SequenceReader(store.path_of(row)).messages({"/can"})]
    assert [f.timestamp_ns - T0 for f in back] == list(range(1000)) and rec.stats.can_written == 1000


def test_disk_full_keeps_recording_alive_evicts_and_reports(tmp_path):
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=5.0))
    drive(rec, 12.0)  # two finished sequences and one open
    first = store.catalog.sequences()[0]
    # the filesystem is now nearly full: below the low watermark, and writes fail; once the oldest is
    # evicted there is room for one sequence more (half a sequence of slack: sizes differ by a few bytes)
    slack = first.bytes // 2
    store.statvfs = FakeDisk(store.root, capacity=store.catalog.total_bytes() + 2 * first.bytes + slack)
    store.free_low_bytes = store.free_high_bytes = 3 * first.bytes
    with durable.simulate(durable.Faults(enospc_after_bytes=3_000)):
        drive(rec, 6.0, start=T0 + 12 * 10**9, seed=2)
    assert rec.stats.disk_errors >= 1 and "disk full" in rec.stats.last_error
    assert store.catalog.sequence(first.id) is None  # the write failure made room by evicting the oldest
    drive(rec, 6.0, start=T0 + 18 * 10**9, seed=3)  # the disk has room again
    rec.close()
    rows = store.catalog.sequences()
    assert all(r.state == "complete" for r in rows), [(r.id, r.state, r.integrity) for r in rows]
    assert rec.stats.sequences_salvaged >= 1
    resumed = [r for r in rows if r.start_ns >= T0 + 18 * 10**9]
    assert sum(r.keyframes for r in resumed) >= 10, [(r.id, r.start_ns - T0, r.keyframes) for r in rows]


def test_an_open_sequence_whose_file_another_process_took_is_lost_and_recording_goes_on(tmp_path, caplog):
    """A second recorder, or `store recover` while recording, takes the open .part (the recording lock
    stops both; a person can still delete it): the rollover names that, and the next sequence is
    written; before, the writer waited forever for its file's closed write-behind thread."""
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=5.0))
    drive(rec, 3.0)
    (part,) = store.sequences_dir.glob("*.mcap.part")
    part.unlink()
    t = threading.Thread(target=drive, args=(rec, 9.0), kwargs={"start": T0 + 3 * 10**9, "seed": 1}, daemon=True)
    t.start()
    t.join(timeout=60)
    assert not t.is_alive(), "the recorder hung on the lost file"
    rec.close()
    assert "was removed or renamed while it was being recorded" in rec.stats.last_error
    assert "event=sequence_lost" in caplog.text and rec.stats.disk_errors == 1
    rows = store.catalog.sequences()
    assert [r.state for r in rows] == ["open", "complete", "complete"]  # start-up reconciliation drops the first
    assert rows[1].keyframes >= 8 and sum(r.keyframes for r in rows[1:]) >= 14


def test_selector_skips_a_tick_without_a_near_frame():
    sel = KeyframeSelector(("A", "B"), 500_000_000, 500_000_000, stall_ns=2 * 10**9)
    sel.add_pose(PoseSample(0, Pose.identity(), "sim"))
    sel.add_pose(PoseSample(10**10, Pose.identity(), "sim"))
    out = []
    for t in (0, 500_000_000, 1_000_000_000, 1_500_000_000):
        sel.add_frame(CameraFrame("A", t, b"a"))
        out += sel.poll()
    for t in (0, 1_000_000_000, 1_500_000_000):  # B misses the 0.5 s tick
        sel.add_frame(CameraFrame("B", t, b"b"))
        out += sel.poll()
    assert [e.keyframe_ns for e in out] == [0, 1_000_000_000, 1_500_000_000] and sel.incomplete == 1


def test_pose_interpolation_is_slerp():
    a, b = Pose.from_xy_yaw(0, 0, 0.0), Pose.from_xy_yaw(2, 4, 1.0)
    m = interpolate(a, b, 0.25)
    assert m.translation == pytest.approx((0.5, 1.0, 0.0)) and m.yaw == pytest.approx(0.25)


def test_an_error_that_repeats_every_step_is_logged_once_and_counted_every_time(tmp_path, caplog, monkeypatch):
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=5.0))

    def bad(frame):
        raise ValueError(f"cannot encode CAN id {frame.arbitration_id % 2}")

    monkeypatch.setattr(rec, "_on_can", bad)
    for k in range(40):
        rec.submit_can(CanFrame(T0 + k, k, b"\x00", channel="can0"))
    stop = threading.Event()
    stop.set()
    rec.run(stop)  # each step takes one frame and fails; it ends when the queue is empty
    assert rec.stats.errors == 40
    assert caplog.text.count("event=recorder_error") == 40  # alternating: each differs from the one before
    caplog.clear()
    monkeypatch.setattr(rec, "_on_can", lambda frame: bad(CanFrame(T0, 0, b"", channel="can0")))
    for k in range(40):
        rec.submit_can(CanFrame(T0 + k, k, b"\x00", channel="can0"))
    rec.run(stop)
    assert rec.stats.errors == 80 and caplog.text.count("event=recorder_error") == 1


def test_each_sequence_starts_with_the_map_in_force_and_a_new_map_is_written_when_it_takes_effect(tmp_path):
    from edge_omen.sequence.records import Lane, LaneMap

    def lanes(y):
        return LaneMap((Lane(1, "lane", ((0.0, y), (100.0, y))), Lane(2, "pavement", ((0.0, y + 4), (100.0, y + 4)))))

    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=20.0))
    rec.submit_map(T0, lanes(0.0))
    rec.submit_map(T0 + 30 * 10**9, lanes(3.5))  # mid-way through the second sequence
    drive(rec, 45.0)
    rec.close()
    rows = store.catalog.sequences()
    assert len(rows) == 3
    got = []
    for row in rows:
        r = SequenceReader(store.path_of(row))
        got.append([(m.log_time_ns, fmt.decode_lane_map(m.data)[1]) for m in r.messages({"/map"})])
        assert len(list(r.messages({"/map/scene"}))) == len(got[-1])  # and its picture, for Foxglove
        for kf in r.keyframes(with_images=False):
            assert kf.lane_map == lanes(0.0 if kf.timestamp_ns < T0 + 30 * 10**9 else 3.5), (row.id, kf.timestamp_ns)
    assert [len(g) for g in got] == [1, 2, 1]
    assert [t for t, _ in got[0]] == [rows[0].start_ns] and got[1][0][0] == rows[1].start_ns
    assert T0 + 30 * 10**9 <= got[1][1][0] < T0 + 30 * 10**9 + 10**8  # at the first sample it holds for
    assert got[2] == [(rows[2].start_ns, lanes(3.5))]


def test_a_map_given_while_paused_holds_for_the_drive_after(tmp_path):
    from edge_omen.sequence.records import Lane, LaneMap

    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=60.0))
    rec.pause("parked")
    here = LaneMap((Lane(1, "lane", ((0.0, 0.0), (50.0, 0.0))),))
    for i in range(1000):  # a parked day of simulated worlds: the recorder keeps only the newest
        rec.submit_map(T0 - 1000 + i, LaneMap((Lane(1, "lane", ((0.0, float(i)), (50.0, float(i)))),)))
        rec.step()
    rec.submit_map(T0, here)
    rec.step()
    assert len(rec._maps) == 1
    rec.resume()
    drive(rec, 3.0)
    rec.close()
    (row,) = store.catalog.sequences()
    assert {kf.lane_map for kf in SequenceReader(store.path_of(row)).keyframes(with_images=False)} == {here}


def test_after_every_source_fell_silent_the_first_sample_of_any_kind_starts_the_next_sequence(tmp_path):
    """CAN and pose are taken before camera frames, so after a silence (the rig off; the simulated vehicle
    moving to a new world) the next drive's first CAN frames came before its first image: they must not
    land in the tail of the last drive."""
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=60.0, gap_s=2.0))
    first = drive(rec, 5.0)
    second_start = T0 + 8 * 10**9  # 3 s of silence after the first drive
    second = drive(rec, 5.0, start=second_start)
    rec.close()
    rows = store.catalog.sequences()
    assert len(rows) == 2
    assert rows[0].end_ns < second_start <= rows[1].start_ns < second_start + 10**8
    back = [[fmt.decode_can(m.data) for m in SequenceReader(store.path_of(r)).messages({"/can"})] for r in rows]
    assert back == [first["can"], second["can"]]
    poses = [m.log_time_ns for m in SequenceReader(store.path_of(rows[0])).messages({"/tf"})]
    assert max(poses) < second_start


def test_frames_still_queued_from_before_a_silence_go_into_the_file_it_ends(tmp_path):
    """The writer takes CAN first: when the next drive's first CAN frame breaks the silence, the last
    drive's final images and poses may still be waiting in their queues; they belong to its file."""
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=60.0, gap_s=2.0, frame_hz=10.0))  # every late frame kept
    drive(rec, 5.0)
    late = [T0 + 5 * 10**9 + k * 10**8 for k in range(5)]  # the drive's last half second, not taken yet
    for t in late:
        for cam in CAMS:
            rec.submit_frame(CameraFrame(cam.name, t, JPG))
        rec.submit_pose(PoseSample(t, Pose.from_xy_yaw(50.0, 0.0, 0.0), "odometry"))
    rec.submit_can(CanFrame(T0 + 8 * 10**9, 0x100, b"\x01", channel="can0"))  # the next drive speaks
    rec.step()
    drive(rec, 3.0, start=T0 + 8 * 10**9 + 10**7)
    rec.close()
    rows = store.catalog.sequences()
    assert len(rows) == 2 and rows[1].start_ns == T0 + 8 * 10**9
    images = [sorted({m.log_time_ns for m in SequenceReader(store.path_of(r)).messages({"/camera/CAM_FRONT/image"})})
              for r in rows]
    assert set(late) <= set(images[0]) and min(images[1]) > T0 + 8 * 10**9
    poses = [m.log_time_ns for m in SequenceReader(store.path_of(rows[1])).messages({"/tf"})]
    assert min(poses) > T0 + 8 * 10**9
