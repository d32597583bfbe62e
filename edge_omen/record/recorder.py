"""The drive recorder: sources in, one sequence file at a time out, never blocking a source.

Sources call `submit_*` from their own threads; each call only puts the sample in a bounded queue.
One writer thread (`run`) owns the open sequence: it takes CAN and pose samples first and camera
frames after, so when the disk is slow it is camera frames that queue up and are dropped first (the
CAN queue is far larger). CAN and pose wait in deques (append and popleft are atomic, and a thousand
frames a second through queue.Queue's locks cost more than encoding them); camera frames in a Queue,
which the idle writer blocks on. A new sequence starts every `duration_s` and after a gap in camera frames
or in all samples (whichever kind comes first after a silence opens the next one); before each, a
retention pass keeps the store in bounds. If a write fails (disk full), the torn file is salvaged,
eviction runs, and recording goes on in a new sequence. While paused (the vehicle stands
in park: pause.py) samples are counted and let go, and no sequence is open.
A source that knows the map the poses are in (the simulated vehicle; a localiser on an HD map) hands it
over with `submit_map`: each sequence then starts with the map in force at its start, and a new map
that takes effect while one is open is written into it at the first camera frame of its time.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone

from ..errors import DiskError, OutputError
from ..sequence.records import CameraCalibration, CanFrame, LaneMap, SequenceMeta
from ..sequence.writer import SequenceWriter
from ..store.catalog import SequenceRow
from ..store.reconcile import recover_recording
from ..store.retention import enforce
from ..store.store import Store
from .keyframes import Emit, KeyframeSelector
from .samples import CameraFrame, PoseSample

log = logging.getLogger("edge_omen.record")

CAMERA_FRAMES_PER_STEP = 32  # camera frames taken per turn of the loop, between CAN drains
OPEN_RETRY_NS = 1_000_000_000  # after a sequence could not be started, wait this much sample time


@dataclass(frozen=True)
class RecorderSettings:
    vehicle: str = "sim-vehicle"
    source: str = "drive"  # the stored sequences' source: drive, or sim for the simulated vehicle
    keyframe_hz: float = 2.0
    frame_hz: float = 2.0
    duration_s: float = 20.0
    gap_s: float = 2.0
    flush_interval_s: float = 1.0
    chunk_bytes: int = 1024 * 1024
    compression: str = "zstd"
    camera_queue_frames: int = 256
    can_queue_frames: int = 200_000
    pose_source: str = "unknown"
    sim_version: str | None = None
    annotated_classes: tuple[str, ...] = ()


@dataclass
class RecorderStats:
    frames_in: int = 0
    frames_dropped: int = 0
    frames_written: int = 0
    can_in: int = 0
    can_dropped: int = 0
    can_written: int = 0
    poses_in: int = 0
    poses_dropped: int = 0
    paused: str | None = None  # why recording is paused now (None: recording)
    samples_paused: int = 0  # camera, CAN and pose samples let go while paused
    keyframes: int = 0
    keyframes_incomplete: int = 0
    keyframes_no_pose: int = 0
    sequences_finished: int = 0
    sequences_salvaged: int = 0
    bytes_finished: int = 0
    disk_errors: int = 0
    errors: int = 0  # unexpected failures caught at the loop boundary
    last_error: str | None = None
    open_sequence: str | None = None
    finished: list[str] = field(default_factory=list)


POSE_HINTS = {"odometry": "odometry needs the DBC's speed and yaw-rate signals",
              "gnss": "GNSS needs RMC sentences with a fix"}


def skipped_note(stats: RecorderStats, pose_source: str) -> str | None:
    """Why keyframes were not written, in words, or None when none were skipped."""
    if not (stats.keyframes_no_pose or stats.keyframes_incomplete):
        return None
    hint = POSE_HINTS.get(pose_source)
    return (f"keyframes skipped: {stats.keyframes_no_pose} without a pose ({stats.poses_in} pose samples in from "
            f"{pose_source}{'; ' + hint if hint else ''}), {stats.keyframes_incomplete} missing a camera")


class Recorder:
    def __init__(self, store: Store, cameras: list[CameraCalibration], settings: RecorderSettings,
                 on_finished: Callable[[SequenceRow], None] | None = None) -> None:
        self.store = store
        self.cameras = cameras
        self.s = settings
        self.on_finished = on_finished
        self.stats = RecorderStats()
        self._cam_q: queue.Queue[CameraFrame] = queue.Queue(settings.camera_queue_frames)
        self._can_q: deque[CanFrame] = deque()
        self._pose_q: deque[PoseSample] = deque()
        self._lock = threading.Lock()  # guards the counters sources bump
        self._writer: SequenceWriter | None = None
        self._selector: KeyframeSelector | None = None
        self._seq_id: str | None = None
        self._seq_start = 0
        self._last_frame_ns: int | None = None
        self._last_sample_ns: int | None = None  # the newest sample of any kind in the open sequence
        self._retry_ns = 0
        self._open_failures = 0  # attempts in a row that could not start a sequence
        self._last_error_logged: str | None = None
        self._paused: str | None = None
        self._maps: deque[tuple[int, LaneMap]] = deque()  # submitted, not yet in force (from time, map)
        self._map: LaneMap | None = None  # in force at the samples being written
        self._map_written = False  # the open sequence holds self._map

    # --- called by sources, from any thread; never block -------------------------------------------

    def submit_frame(self, f: CameraFrame) -> bool:
        return self._put(self._cam_q, f, "frames")

    def submit_can(self, f: CanFrame) -> bool:
        return self._append(self._can_q, f, "can")

    def submit_pose(self, s: PoseSample) -> bool:
        return self._append(self._pose_q, s, "poses")

    def submit_map(self, from_ns: int, lane_map: LaneMap) -> None:
        """The map poses are in from sample time `from_ns` on (kept while paused: it holds after)."""
        self._maps.append((from_ns, lane_map))

    def pause(self, why: str) -> None:
        """Let samples go from now on; the writer finishes the open sequence. Called from a source thread;
        the daemon reports the change (`event=recording_paused`)."""
        self._paused = self.stats.paused = why

    def resume(self) -> None:
        self._paused = self.stats.paused = None

    @property
    def paused(self) -> bool:
        return self._paused is not None

    def _put(self, q: queue.Queue, item: object, kind: str) -> bool:
        if self._paused is not None:
            return self._count("samples_paused", False)
        try:
            q.put_nowait(item)
        except queue.Full:
            return self._count(f"{kind}_dropped", False)
        return self._count(f"{kind}_in", True)

    def _append(self, q: deque, item: object, kind: str) -> bool:
        """_put for a deque: bounded by can_queue_frames (sources racing past the check by a frame or two
        is harmless)."""
        if self._paused is not None:
            return self._count("samples_paused", False)
        if len(q) >= self.s.can_queue_frames:
            return self._count(f"{kind}_dropped", False)
        q.append(item)
        return self._count(f"{kind}_in", True)

    def _count(self, counter: str, result: bool) -> bool:
        with self._lock:
            setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        return result

    # --- the writer thread -------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Write until `stop` is set and the queues are drained; then finish the open sequence."""
        while True:
            try:
                busy = self.step(wait_s=0.02)
            except Exception as e:  # the loop boundary: a bad sample must not stop recording
                self.stats.errors += 1
                self.stats.last_error = repr(e)
                if repr(e) != self._last_error_logged:  # one that repeats every step is told once, not per step
                    log.exception("event=recorder_error error=%r (said again only when another error comes)", e)
                    self._last_error_logged = repr(e)
                busy = True
            if stop.is_set() and not busy:
                break
        self.close()

    def step(self, wait_s: float = 0.0) -> bool:
        """Process what is queued now. Returns whether anything was processed."""
        if self._paused is not None:
            busy = self._let_go()
            if not busy and wait_s:
                time.sleep(wait_s)  # nothing comes in while paused: do not spin
            return busy
        busy = bool(self._can_q or self._pose_q)
        while self._can_q:  # this thread is the only one taking, so a non-empty deque stays non-empty
            self._on_can(self._can_q.popleft())
        while self._pose_q:
            self._on_pose(self._pose_q.popleft())
        for i in range(CAMERA_FRAMES_PER_STEP):
            try:
                f = self._cam_q.get(timeout=wait_s) if (i == 0 and not busy and wait_s) else self._cam_q.get_nowait()
            except queue.Empty:
                break
            self._on_frame(f)
            busy = True
        return busy

    def _let_go(self) -> bool:
        """Paused: finish the open sequence, and let go of what was queued before the pause (its last moments
        of the drive, or samples a source sent as the pause began)."""
        self.close()
        while len(self._maps) > 1:  # maps of a parked day's worlds: only the newest can still be in force
            self._map = self._maps.popleft()[1]
            self._map_written = False
        n = 0
        for dq in (self._can_q, self._pose_q):
            while dq:
                dq.popleft()
                n += 1
        while True:
            try:
                self._cam_q.get_nowait()
            except queue.Empty:
                break
            n += 1
        with self._lock:
            self.stats.samples_paused += n
        self._last_frame_ns = None
        return n > 0

    def close(self) -> None:
        """Finish the open sequence (its last, undecided keyframe tick is dropped)."""
        if self._writer is None:
            return
        writer, seq_id = self._writer, self._seq_id
        self._writer = self._selector = self._seq_id = None
        self.stats.open_sequence = None
        try:
            writer.close()
            row = self.store.finish(seq_id, summary=writer.summary())  # type: ignore[arg-type]
        except (DiskError, OutputError) as e:
            self._disk_error(e, writer, seq_id)  # type: ignore[arg-type]
            return
        self.stats.sequences_finished += 1
        self.stats.bytes_finished += row.bytes
        self.stats.finished.append(row.id)
        log.info("event=sequence_finished id=%s keyframes=%d bytes=%d", row.id, row.keyframes, row.bytes)
        if self.on_finished is not None:
            self.on_finished(row)

    # --- per sample --------------------------------------------------------------------------------

    def _on_can(self, f: CanFrame) -> None:
        if self._open_for(f.timestamp_ns):
            self._guard(lambda w: w.write_can(f))
            self.stats.can_written += 1

    def _on_pose(self, s: PoseSample) -> None:
        if self._open_for(s.t_ns):
            self._guard(lambda w: w.write_pose(s.t_ns, s.pose))
            if self._selector is not None:
                self._selector.add_pose(s)
                self._emit(self._selector.poll())

    def _on_frame(self, f: CameraFrame) -> None:
        if self._last_frame_ns is not None and f.t_ns - self._last_frame_ns > self.s.gap_s * 1e9:
            log.info("event=camera_gap gap_s=%.1f", (f.t_ns - self._last_frame_ns) / 1e9)
            self.close()
        self._last_frame_ns = f.t_ns
        if not self._open_for(f.t_ns) or self._selector is None:
            return
        self._map_for(f.t_ns)
        self._emit([self._selector.add_frame(f)])
        self._emit(self._selector.poll())

    def _emit(self, emits: list[Emit]) -> None:
        for e in emits:
            for img in e.images:
                self._guard(lambda w, img=img: w.write_image(img.camera, img.t_ns, img.jpeg))
                self.stats.frames_written += 1
            if e.keyframe_ns is not None and e.pose is not None:
                self._guard(lambda w, e=e: (w.write_pose(e.keyframe_ns, e.pose),
                                            w.write_keyframe(e.keyframe_ns, e.image_times)))
                self.stats.keyframes += 1
        if self._selector is not None:
            self.stats.keyframes_incomplete = self._selector.incomplete
            self.stats.keyframes_no_pose = self._selector.no_pose

    def _open_for(self, t_ns: int) -> bool:
        """Make sure a sequence is open that sample time `t_ns` belongs to. False if none could be."""
        if self._writer is not None and t_ns - self._seq_start >= self.s.duration_s * 1e9:
            self.close()
        last = self._last_sample_ns
        if self._writer is not None and last is not None and t_ns - last > self.s.gap_s * 1e9:
            # every source fell silent (the rig was off, or the simulated vehicle moved to a new world): the
            # drive after it is another sequence, whichever source speaks first (CAN runs ahead of cameras)
            self._catch_up(t_ns - int(self.s.gap_s * 1e9))  # the file's last samples may still wait behind
            last = max(last, self._last_sample_ns or 0)  # what catch-up wrote only moves it forward
            log.info("event=recording_gap gap_s=%.1f", (t_ns - last) / 1e9)
            self.close()
        if self._writer is None:
            self._open(t_ns)  # a new file starts with no samples (_last_sample_ns None)
        if self._writer is not None:
            self._last_sample_ns = t_ns if self._last_sample_ns is None else max(self._last_sample_ns, t_ns)
        return self._writer is not None

    def _catch_up(self, until_ns: int) -> None:
        """Before a silence ends the open file: the camera frames and poses from before it (at or before
        `until_ns`) that still wait behind the CAN frame that broke it go into that file, not the next
        (this thread alone takes from the queues)."""
        while self._pose_q and self._pose_q[0].t_ns <= until_ns:
            self._on_pose(self._pose_q.popleft())
        while True:
            with self._cam_q.mutex:
                if not self._cam_q.queue or self._cam_q.queue[0].t_ns > until_ns:
                    return
            self._on_frame(self._cam_q.get_nowait())

    def _map_for(self, t_ns: int) -> None:
        """Write the map in force at `t_ns` if the open sequence does not hold it yet. Only at a sequence's
        start and at camera frames: keyframes are what a map serves, and CAN and pose run ahead of the
        camera queue (a simulated world's next map must not land in the tail of the last one's drive)."""
        while self._maps and self._maps[0][0] <= t_ns:
            self._map = self._maps.popleft()[1]
            self._map_written = False
        if self._map is not None and not self._map_written:
            self._map_written = True
            self._guard(lambda w, m=self._map: w.write_map(t_ns, m))

    def _open(self, t_ns: int) -> None:
        if t_ns < self._retry_ns:
            return  # the last attempt failed moments ago: samples until then are lost, and counted
        seq_id = f"{self.s.vehicle}-{_stamp(t_ns)}"
        names = tuple(c.name for c in self.cameras)
        begun = False
        try:
            enforce(self.store)
            path = self.store.begin(seq_id, start_ns=t_ns, source=self.s.source, cameras=names)
            begun = True
            meta = SequenceMeta(sequence_id=seq_id, source=self.s.source, cameras=names,  # type: ignore[arg-type]
                                keyframe_hz=self.s.keyframe_hz, annotated_classes=self.s.annotated_classes,
                                sim_version=self.s.sim_version, pose_source=self.s.pose_source, start_ns=t_ns)
            self._writer = SequenceWriter(path, meta, self.cameras, flush_interval_s=self.s.flush_interval_s,
                                          chunk_bytes=self.s.chunk_bytes, compression=self.s.compression)
        except (DiskError, OutputError) as e:
            self.stats.disk_errors += 1
            self.stats.last_error = str(e)
            self._retry_ns = t_ns + OPEN_RETRY_NS
            self._open_failures += 1  # a fault that lasts (a read-only mount) is said once, then when it clears
            level = logging.ERROR if self._open_failures == 1 else logging.DEBUG
            log.log(level, "event=sequence_open_failed id=%s error=%s (retried every %.0f s of recording; said "
                    "again when it works)", seq_id, e, OPEN_RETRY_NS / 1e9)
            if begun:
                try:
                    self.store.abort(seq_id)
                except (DiskError, OutputError):
                    pass  # start-up reconciliation drops the empty recording
            return
        if self._open_failures:
            log.warning("event=sequence_open_recovered id=%s failed_attempts=%d", seq_id, self._open_failures)
            self._open_failures = 0
        self._seq_id, self._seq_start = seq_id, t_ns
        self._last_sample_ns = None
        self._map_written = False
        self._map_for(t_ns)
        self._last_frame_ns = None
        self._selector = KeyframeSelector(names, int(1e9 / self.s.keyframe_hz), int(1e9 / self.s.frame_hz),
                                          stall_ns=int(self.s.gap_s * 1e9))
        self.stats.open_sequence = seq_id
        log.info("event=sequence_started id=%s", seq_id)

    def _guard(self, op: Callable[[SequenceWriter], object]) -> None:
        if self._writer is None:
            return
        try:
            op(self._writer)
        except (DiskError, OutputError) as e:
            writer, seq_id = self._writer, self._seq_id
            self._writer = self._selector = self._seq_id = None
            self.stats.open_sequence = None
            self._disk_error(e, writer, seq_id)  # type: ignore[arg-type]

    def _disk_error(self, e: Exception, writer: SequenceWriter, seq_id: str) -> None:
        """Keep recording alive: salvage what is durable, make room, carry on in a new sequence."""
        self.stats.disk_errors += 1
        self.stats.last_error = str(e)
        log.error("event=write_failed id=%s error=%s", seq_id, e)
        part = writer.abandon()
        if not part.exists():
            log.error("event=sequence_lost id=%s (its file is gone: nothing to salvage)", seq_id)
            return
        try:
            report = enforce(self.store)
            if report.evicted:
                log.warning("event=evicted_after_write_failure n=%d freed=%d", len(report.evicted), report.freed_bytes)
            recover_recording(self.store, part)
            self.stats.sequences_salvaged += 1
        except (DiskError, OutputError) as again:
            log.error("event=salvage_failed id=%s error=%s (start-up reconciliation will retry)", seq_id, again)


def _stamp(t_ns: int) -> str:
    dt = datetime.fromtimestamp(t_ns / 1e9, tz=timezone.utc)
    return dt.strftime("%Y%m%dT%H%M%S") + f"{(t_ns // 1_000_000) % 1000:03d}Z"

