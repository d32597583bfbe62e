"""The CAN bus as written decodes with the shipped DBC to the simulated state (poses as written)."""

from __future__ import annotations

from collections import Counter
from importlib import resources

import cantools
import numpy as np
import pytest

from edge_omen.errors import BadInput
from edge_omen.sequence import format as fmt
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sequence.records import CanFrame
from edge_omen.sim.vehicle_can import MESSAGES, decode, load_dbc


def _bus(path):
    """[(t_ns, message name, signals)] and the ego poses [(t_ns, x, y, yaw)] of a sequence."""
    reader = SequenceReader(path)
    frames, poses = [], []
    for m in reader.messages({"/can", "/tf"}):
        if m.topic == "/can":
            f = fmt.decode_can(m.data)
            name, values = decode(f)
            frames.append((f.timestamp_ns, name, values))
        else:
            for t, parent, child, pose in fmt.decode_transforms(m.data):
                poses.append((t, pose.translation[0], pose.translation[1], pose.yaw))
    return frames, np.array(sorted(set(poses)))


def _signal(frames, message, signal):
    return [(t, v[signal]) for t, name, v in frames if name == message]


def test_every_frame_decodes_with_the_shipped_dbc_file_at_its_rate(sim_files):
    frames, poses = _bus(sim_files["tiny"])
    span_s = (poses[-1, 0] - poses[0, 0]) / 1e9
    counts = Counter(name for _, name, _ in frames)
    for spec in MESSAGES:
        expected = span_s * 1e9 / spec.period_ns
        assert abs(counts[spec.name] - expected) <= 1.5, (spec.name, counts[spec.name], expected)
    path = resources.files("edge_omen.sim").joinpath("vehicle.dbc")
    db = cantools.database.load_file(str(path))
    assert {m.name for m in db.messages} == {s.name for s in MESSAGES}
    counters = [v["Counter"] for _, name, v in frames if name == "IMU"]
    assert counters[:17] == [i % 16 for i in range(counters[0], counters[0] + 17)]


def test_speed_and_yaw_rate_on_the_bus_match_the_written_poses(sim_files):
    frames, poses = _bus(sim_files["tiny"])
    t = poses[:, 0]
    dt = np.diff(t) / 1e9
    speed = np.hypot(np.diff(poses[:, 1]), np.diff(poses[:, 2])) / dt
    yaw_rate = np.diff(np.unwrap(poses[:, 3])) / dt
    mid = (t[1:] + t[:-1]) / 2
    for ts, v in _signal(frames, "GEAR_PEDALS", "VehicleSpeed"):
        if mid[0] <= ts <= mid[-1]:
            assert v == pytest.approx(np.interp(ts, mid, speed), abs=0.35)
    for ts, w in _signal(frames, "IMU", "YawRate"):
        if mid[0] <= ts <= mid[-1]:
            assert w == pytest.approx(np.interp(ts, mid, yaw_rate), abs=0.03)
    wheels = [(v["WheelSpeedRL"] + v["WheelSpeedRR"]) / 2 / 3.6 for _, n, v in frames if n == "WHEEL_SPEEDS"]
    assert max(wheels) > 1.0, "the ego should be driving in this sequence"


def test_a_parked_ego_reports_park_and_stands_still(sim_files):
    frames, poses = _bus(sim_files["parked"])
    assert {v for _, v in _signal(frames, "GEAR_PEDALS", "Gear")} == {"P"}
    assert {v for _, v in _signal(frames, "GEAR_PEDALS", "VehicleSpeed")} == {0.0}
    assert {v for _, v in _signal(frames, "IGNITION", "ParkingBrake")} == {1}
    assert {v for _, v in _signal(frames, "IGNITION", "Ignition")} == {0}
    assert np.ptp(poses[:, 1]) == 0 and np.ptp(poses[:, 2]) == 0


def test_pulling_out_cranks_the_ignition_then_shifts_to_drive_and_moves(sim_files):
    frames, poses = _bus(sim_files["pull_out"])
    gears = [v for _, v in _signal(frames, "GEAR_PEDALS", "Gear")]
    assert gears[0] == "P" and gears[-1] == "D" and gears.index("D") == len(gears) - gears[::-1].index("P")
    states = [v for _, v in _signal(frames, "IGNITION", "IgnitionState")]
    assert "START" in states and states.index("START") < states.index("ON")
    charging = [v for _, v in _signal(frames, "BATTERY", "Charging")]
    assert charging[-1] == 0
    t_drive = next(t for t, v in _signal(frames, "GEAR_PEDALS", "Gear") if v == "D")
    before = poses[poses[:, 0] < t_drive]
    after = poses[poses[:, 0] > t_drive + 2e9]
    assert np.ptp(before[:, 1]) == 0
    if len(after):
        assert np.hypot(after[-1, 1] - before[-1, 1], after[-1, 2] - before[-1, 2]) > 0.5


def test_a_corrupted_frame_is_refused_by_its_checksum():
    msg = load_dbc().get_message_by_name("IMU")
    good = bytearray(msg.encode({"YawRate": 0.1, "LatAccel": 0.0, "LongAccel": 0.0, "Counter": 1, "Checksum": 0}))
    from edge_omen.sim.vehicle_can import checksum

    good[7] = checksum(msg.frame_id, bytes(good))
    assert decode(CanFrame(0, msg.frame_id, bytes(good)))[0] == "IMU"
    bad = bytearray(good)
    bad[0] ^= 0x01
    with pytest.raises(BadInput, match="checksum"):
        decode(CanFrame(0, msg.frame_id, bytes(bad)))
    with pytest.raises(BadInput, match="not in the vehicle DBC"):
        decode(CanFrame(0, 0x7FF, bytes(8)))
