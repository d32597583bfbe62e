import threading
import time

import can
import cv2
import numpy as np
import pytest

from edge_omen.config import CameraConfig, CanConfig
from edge_omen.errors import BadInput
from edge_omen.record.camera import OpenCVCamera, SpoolCamera
from edge_omen.record.can_bus import CanBusSource, CanReplaySource
from edge_omen.record.gnss import NmeaPose
from edge_omen.record.recorder import Recorder, RecorderSettings
from edge_omen.sequence import format as fmt
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sequence.records import CanFrame
from edge_omen.store.store import Store

FRAMES = [
    can.Message(timestamp=1_700_000_000.000100, arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False,
                channel="can0"),
    can.Message(timestamp=1_700_000_000.001250, arbitration_id=0x1ABCDEF0, data=bytes(range(8)), is_extended_id=True,
                channel="can0"),
    can.Message(timestamp=1_700_000_000.002500, arbitration_id=0x7FF, is_remote_frame=True, dlc=4, is_extended_id=False,
                channel="can0"),
    can.Message(timestamp=1_700_000_000.003750, arbitration_id=0x456, data=bytes(range(64)), is_fd=True,
                bitrate_switch=True, error_state_indicator=True, is_extended_id=False, channel="can1"),
    can.Message(timestamp=1_700_000_000.005000, arbitration_id=0x457, data=bytes(range(12)), is_fd=True,
                is_extended_id=False, channel="can1"),
]


def cam_cfg(**kw):
    base = dict(name="CAM_FRONT", source="file:x", width=64, height=48, K=(50, 0, 32, 0, 50, 24, 0, 0, 1),
                translation=(1.0, 0.0, 1.5), fps=10.0)
    return CameraConfig(**{**base, **kw})


def test_video_file_camera_delivers_jpeg_frames(tmp_path, make_video):
    path = make_video(tmp_path / "clip.avi")
    got = []
    cam = OpenCVCamera(cam_cfg(source=f"file:{path}"), got.append, pace=False)
    cam.run(threading.Event())
    assert len(got) == 12 and cam.frames == 12
    img = cv2.imdecode(np.frombuffer(got[5].jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (48, 64, 3) and abs(int(img.mean()) - 100) <= 3  # resized to the calibrated size


def test_missing_video_file_is_a_named_error():
    with pytest.raises(BadInput, match="camera source file not found"):
        OpenCVCamera(cam_cfg(source="file:/no/such.avi"), print).run(threading.Event())
    with pytest.raises(BadInput, match="is not v4l2:DEVICE"):
        OpenCVCamera(cam_cfg(source="webcam"), print).run(threading.Event())


def test_spool_directory_takes_frames_in_time_order_and_rejects_junk(tmp_path):
    jpg = cv2.imencode(".jpg", np.zeros((4, 4, 3), np.uint8))[1].tobytes()
    for t in (300, 100, 2000):
        (tmp_path / f"{t}.jpg").write_bytes(jpg)
    (tmp_path / "frame.jpg").write_bytes(jpg)
    (tmp_path / "400.jpg").write_bytes(b"not a jpeg")
    (tmp_path / ".500.jpg.tmp").write_bytes(jpg)  # still being written by the camera stack
    got = []
    cam = SpoolCamera(cam_cfg(source=f"spool:{tmp_path}"), got.append)
    cam.poll()
    assert [f.t_ns for f in got] == [100, 300, 2000] and cam.rejected == 2
    assert [p.name for p in tmp_path.iterdir()] == [".500.jpg.tmp"]


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_can_log_replay_through_the_recorder_stores_every_frame_exactly(tmp_path, suffix):
    log_path = tmp_path / f"drive{suffix}"
    with can.Logger(str(log_path)) as logger:
        for m in FRAMES:
            logger.on_message_received(m)
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, [], RecorderSettings())
    src = CanReplaySource(CanConfig(interface="replay", replay_log=str(log_path), replay_realtime=False),
                          rec.submit_can)
    src.run(threading.Event())
    rec.step()
    rec.close()
    row = store.catalog.sequences()[0]
    back = [fmt.decode_can(m.data) for m in SequenceReader(store.path_of(row)).messages({"/can"})]
    extra = {"relative_timestamp": False} if suffix == ".asc" else {}
    expected = [CanFrame.from_can(m) for m in can.LogReader(str(log_path), **extra)]
    assert back == expected and len(back) == len(FRAMES)
    for b, m in zip(back, FRAMES):  # and the log kept what was sent, flags included
        assert (b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_fd, b.bitrate_switch,
                b.error_state_indicator) == (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_fd,
                                             m.bitrate_switch, m.error_state_indicator)
        # logs keep microseconds; ASC keeps absolute time only to 0.1 s (its header), relative exactly
        offset = back[0].timestamp_ns - round(FRAMES[0].timestamp * 1e9) if suffix == ".asc" else 0
        assert abs(b.timestamp_ns - offset - round(m.timestamp * 1e9)) <= 1000
        if not m.is_remote_frame:
            assert b.data == bytes(m.data)


def test_virtual_bus_frames_reach_the_sink():
    got = []
    src = CanBusSource(CanConfig(interface="virtual", channel="edge-omen-test"), got.append)
    stop = threading.Event()
    t = threading.Thread(target=src.run, args=(stop,))
    t.start()
    assert src.listening.wait(10)
    with can.Bus(interface="virtual", channel="edge-omen-test") as tx:
        for m in FRAMES:
            tx.send(m)
    deadline = time.monotonic() + 5
    while len(got) < len(FRAMES) and time.monotonic() < deadline:
        time.sleep(0.02)
    stop.set()
    t.join()
    assert [f.arbitration_id for f in got] == [m.arbitration_id for m in FRAMES]
    assert got[3].is_fd and got[3].bitrate_switch and got[3].data == bytes(range(64))


def test_replay_of_a_missing_or_unknown_log():
    with pytest.raises(BadInput, match="not found"):
        CanReplaySource(CanConfig(interface="replay", replay_log="/no/such.log"), print)


def test_a_log_that_does_not_parse_is_refused_at_start_or_named_at_its_frame(tmp_path):
    blf = tmp_path / "junk.blf"
    blf.write_bytes(bytes(range(256)) * 8)
    with pytest.raises(BadInput, match=r"junk.blf is malformed at frame 1: BLFParseError"):
        CanReplaySource(CanConfig(interface="replay", replay_log=str(blf)), print)
    log = tmp_path / "cut.log"
    log.write_text("(1735745033.000000) can0 123#0011223344556677\n(1735745033.010000) can0 124#00\n"
                   "(1735745033.020000) can0 12#zz\n")
    got = []
    src = CanReplaySource(CanConfig(interface="replay", replay_log=str(log), replay_realtime=False), got.append)
    with pytest.raises(BadInput, match=r"cut.log is malformed at frame 3: ValueError"):
        src.run(threading.Event())
    assert [f.arbitration_id for f in got] == [0x123, 0x124]  # the frames before the bad line were passed on


def nmea(body: str) -> str:
    checksum = 0
    for ch in body:
        checksum ^= ord(ch)
    return f"${body}*{checksum:02X}"


def test_nmea_rmc_becomes_a_local_enu_pose():
    poses = []
    p = NmeaPose(poses.append)
    assert p.feed(nmea("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")) is None
    p.feed(nmea("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W"))
    p.feed(nmea("GPRMC,123520,A,4807.098,N,01131.000,E,022.4,000.0,230394,003.1,W"))
    p.feed("garbage")
    assert len(poses) == 2 and p.bad_lines == 1
    assert poses[0].pose.translation == pytest.approx((0.0, 0.0, 0.0))
    assert poses[1].pose.translation[1] == pytest.approx(0.06 / 60 * 6378137 * 3.141592653589793 / 180, rel=1e-6)
    assert poses[1].pose.yaw == pytest.approx(3.141592653589793 / 2)  # due north
    assert poses[1].t_ns - poses[0].t_ns == 1_000_000_000 and poses[0].source == "gnss"
