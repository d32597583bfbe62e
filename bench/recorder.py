"""Recorder throughput and store operations at scale. Prints one JSON line.

Feeds the recorder as fast as it accepts: six cameras of pre-encoded 1600x900 JPEG at 12 Hz (every
frame kept) plus 1000 CAN frames and 50 poses per second of drive, all built before the clock starts
(a source's own cost is not the recorder's; `submit_*` is timed). Reports the sustainable rate as a
multiple of real time (headroom), CPU seconds per second of drive, drops, and the bytes per second
written against a plain sequential write of the same bytes (the recorded files, read back into memory)
in 1 MiB pieces with the recorder's fsync cadence (one per hand-off: HAND_OFFS_PER_FLUSH per flush
interval of drive), measured in the same run after it (median of three, each after os.sync(); the range
is printed too).
Then times `store ls` and one eviction pass over a 100,000-sequence catalog.

    .venv/bin/python bench/recorder.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from edge_omen.geometry import camera_rotation, make_transform
from edge_omen.record.recorder import Recorder, RecorderSettings
from edge_omen.record.samples import CameraFrame, PoseSample
from edge_omen.sequence.records import CameraCalibration, CanFrame, Pose
from edge_omen.sequence.writer import HAND_OFFS_PER_FLUSH
from edge_omen.store import mirror
from edge_omen.store.catalog import SequenceRow, damage
from edge_omen.store.retention import enforce
from edge_omen.store.store import Store

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
FPS, CAN_HZ, POSE_HZ = 12, 1000, 50
W, H = 1600, 900


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


VARIANTS = 8  # distinct frames per camera, so zstd cannot find whole repeated frames in a chunk


def street_jpegs(rng: np.random.Generator, n: int = len(CAMERAS) * VARIANTS) -> list[bytes]:
    """1600x900 JPEGs with the texture of a street scene (gradients, edges, noise), ~q90."""
    out = []
    for i in range(n):
        img = np.zeros((H, W, 3), np.uint8)
        img[: H // 2] = np.linspace(200, 120, H // 2, dtype=np.uint8)[:, None, None]
        img[H // 2:] = 70
        for _ in range(40):
            x, y = int(rng.integers(0, W - 200)), int(rng.integers(H // 3, H - 100))
            cv2.rectangle(img, (x, y), (x + int(rng.integers(40, 300)), y + int(rng.integers(30, 200))),
                          tuple(int(c) for c in rng.integers(0, 255, 3)), -1)
        img = cv2.add(img, rng.integers(0, 12, img.shape, dtype=np.uint8))
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    return out


def rig() -> list[CameraCalibration]:
    k = (1266.0, 0.0, 800.0, 0.0, 1266.0, 450.0, 0.0, 0.0, 1.0)
    return [CameraCalibration(c, W, H, k, Pose.from_matrix(make_transform(camera_rotation(math.radians(60 * i)),
                                                                          (1.0, 0.0, 1.6))))
            for i, c in enumerate(CAMERAS)]


def drive_feed(seconds: int, jpegs: list[bytes]) -> list[tuple[list[CanFrame], list[PoseSample], list[CameraFrame]]]:
    """Per camera tick: the CAN frames, poses and camera frames a rig delivers in it, in that order."""
    t0_ns = 1_800_000_000_000_000_000
    can_per_frame = CAN_HZ // FPS
    feed = []
    for k in range(seconds * FPS):
        t = t0_ns + k * 10**9 // FPS
        can = [CanFrame(t + j * 10**9 // CAN_HZ, 0x100 + j % 16, (j & 0xFFFF).to_bytes(2, "little") + b"\x00" * 6,
                        channel="can0") for j in range(can_per_frame)]
        poses = [PoseSample(tp, Pose.from_xy_yaw(tp / 1e9 % 1000, 0.0, 0.0), "odometry")
                 for tp in (t + j * 10**9 // POSE_HZ for j in range(POSE_HZ // 4))] if k % (FPS // 4 or 1) == 0 else []
        images = [CameraFrame(c, t + i * 2_000_000, jpegs[(k % VARIANTS) * len(CAMERAS) + i])
                  for i, c in enumerate(CAMERAS)]
        feed.append((can, poses, images))
    return feed


def bench_recorder(seconds: int, root: Path, jpegs: list[bytes], compression: str) -> dict:
    store = Store(root / f"store-{compression}", quota_bytes=10**12)
    rec = Recorder(store, rig(), RecorderSettings(frame_hz=FPS, duration_s=20.0, camera_queue_frames=256,
                                                  compression=compression))
    stop = threading.Event()
    writer = threading.Thread(target=rec.run, args=(stop,))
    feed = drive_feed(seconds, jpegs)  # built before the clock starts, as the JPEGs are: a source's cost is not the recorder's
    cpu0, wall0 = cpu_s(), time.perf_counter()
    writer.start()
    for can_frames, poses, images in feed:
        while rec._cam_q.qsize() > 200:  # accept as fast as the recorder takes, no faster
            time.sleep(0.0005)
        for f in can_frames:
            rec.submit_can(f)
        for p in poses:
            rec.submit_pose(p)
        for im in images:
            rec.submit_frame(im)
    stop.set()
    writer.join()
    wall = time.perf_counter() - wall0
    cpu = cpu_s() - cpu0
    recorded = b"".join(store.path_of(r).read_bytes() for r in store.catalog.sequences())
    written = len(recorded)
    fsyncs = round(seconds / rec.s.flush_interval_s * HAND_OFFS_PER_FLUSH)
    plain = sorted(plain_write_s(root / f"plain-{compression}.bin", recorded, fsyncs) for _ in range(PLAIN_REPEATS))
    plain_s = statistics.median(plain)
    del recorded
    s = rec.stats
    return {"compression": compression, "drive_s": seconds, "headroom_x": round(seconds / wall, 2), "cpu_s_per_drive_s": round(cpu / seconds, 3),
            "frames_dropped": s.frames_dropped, "can_dropped": s.can_dropped, "keyframes": s.keyframes,
            "bytes_per_drive_s": written // seconds, "write_mb_per_s": round(written / wall / 1e6, 1),
            "plain_write_fsyncs": fsyncs,
            "plain_write_mb_per_s": round(written / plain_s / 1e6, 1),
            "plain_write_mb_per_s_range": [round(written / t / 1e6, 1) for t in (plain[-1], plain[0])],
            "write_ratio": round((written / wall) / (written / plain_s), 2)}


PLAIN_REPEATS = 3


def plain_write_s(path: Path, data: bytes, fsyncs: int) -> float:
    """Seconds to write `data` plainly, in 1 MiB pieces with `fsyncs` evenly spaced fsyncs, as the
    recorder hands off. os.sync() first: the recorder's (or the last repeat's) dirty pages still being
    written back would otherwise be paid for here, which made one baseline 1569 MB/s and the next 423."""
    view, piece = memoryview(data), 1 << 20
    starts = range(0, len(data), piece)
    per_sync = max(1, math.ceil(len(starts) / fsyncs))
    os.sync()
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        for i, at in enumerate(starts):
            f.write(view[at:at + piece])
            if (i + 1) % per_sync == 0 or i + 1 == len(starts):
                f.flush()
                os.fsync(f.fileno())
    took = time.perf_counter() - t0
    path.unlink()
    return took


def bench_catalog(root: Path, n: int = 100_000) -> dict:
    store = Store(root / "big", quota_bytes=10**15)
    rows = [SequenceRow(id=f"drive-{i:06d}", file=f"sequences/drive-{i:06d}.mcap", content_sha256="0" * 64,
                        bytes=30 * 2**20, start_ns=i * 20 * 10**9, end_ns=(i + 1) * 20 * 10**9, keyframes=40,
                        source="drive", cameras=CAMERAS, classes={}, annotated_classes=(), sim_version=None,
                        state="complete", integrity="ok", integrity_note=None, added_ns=0).to_sql() for i in range(n)]
    cols = ", ".join(rows[0])
    with store.catalog.transaction() as db:
        db.executemany(f"INSERT INTO sequences ({cols}) VALUES ({', '.join('?' * len(rows[0]))})",
                       [list(r.values()) for r in rows])
        db.executemany("INSERT INTO pins VALUES (?, 'replay', 'b', 0)", [(f"drive-{i:06d}",) for i in range(0, n, 97)])
    t0 = time.perf_counter()
    listed = store.catalog.sequences()
    ls_s = time.perf_counter() - t0
    store.quota_bytes = store.catalog.total_bytes() - 1000 * 30 * 2**20  # one pass must evict 1000
    t0 = time.perf_counter()
    report = enforce(store)
    evict_s = time.perf_counter() - t0
    assert len(listed) == n and len(report.evicted) == 1000
    pins = len(store.catalog.pins())
    t0 = time.perf_counter()
    store.write_mirror()  # what every pin change costs (mirror.py)
    mirror_s = time.perf_counter() - t0
    with store.catalog.transaction() as db:  # the catalog lost its pins: the restore a rebuild does
        db.execute("DELETE FROM pins")
        db.execute("INSERT INTO meta VALUES ('mirror_restore', 'pending')")
    t0 = time.perf_counter()
    restored = mirror.finish_restore(store.catalog)
    restore_s = time.perf_counter() - t0
    assert restored is not None and restored.pins == pins
    t0 = time.perf_counter()
    assert damage(store.root / "catalog.sqlite") is None
    check_s = time.perf_counter() - t0
    return {"catalog_sequences": n, "store_ls_s": round(ls_s, 3), "evict_1000_of_100k_s": round(evict_s, 3),
            "evict_ms_per_sequence": round(evict_s / 1000 * 1e3, 3), "pins": pins,
            "mirror_write_s": round(mirror_s, 4), "mirror_restore_s": round(restore_s, 4),
            "catalog_quick_check_s": round(check_s, 3)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=int, default=20)
    args = ap.parse_args()
    jpegs = street_jpegs(np.random.default_rng(0))
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as d:
        runs = [bench_recorder(args.seconds, Path(d), jpegs, c) for c in ("none", "zstd")]
        out = {"bench": "recorder", "runs": runs,
               "zstd_vs_none_headroom": round(runs[1]["headroom_x"] / runs[0]["headroom_x"], 2),
               **bench_catalog(Path(d))}
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
