"""Recording pauses while the vehicle stands in park (record/pause.py) and resumes as it shifts out."""

import threading
import time

from edge_omen.config import load_config
from edge_omen.record.pause import ParkPause, in_park
from edge_omen.record.recorder import Recorder, RecorderSettings
from edge_omen.record.run import open_session, run_session
from edge_omen.record.vehicle_state import VehicleState
from edge_omen.sequence.reader import SequenceReader
from edge_omen.store.store import Store
from test_recorder import CAMS, T0, drive

PARK, DRIVE = VehicleState(t_ns=1, gear="P", speed_mps=0.0), VehicleState(t_ns=1, gear="D", speed_mps=0.0)


def test_in_park_means_gear_p_and_standing_still():
    assert in_park(PARK)
    assert not in_park(DRIVE)  # waiting at a light in D: a drive
    assert not in_park(VehicleState(t_ns=1, gear="P", speed_mps=0.5))  # rolling
    assert not in_park(VehicleState(t_ns=1, gear="P"))  # speed unknown: record rather than lose a drive


def test_a_pause_finishes_the_sequence_lets_samples_go_and_a_resume_starts_a_new_one(tmp_path):
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=60.0, pose_source="odometry"))
    pause = ParkPause(rec, while_parked=False)
    drive(rec, 6.0)
    pause.feed(PARK)
    assert rec.paused and rec.stats.paused
    drive(rec, 6.0, start=T0 + 10 * 10**9, seed=1)  # parked: everything sent is let go
    assert rec.stats.open_sequence is None and len(store.catalog.sequences()) == 1
    pause.feed(DRIVE)
    assert not rec.paused and rec.stats.paused is None
    drive(rec, 6.0, start=T0 + 20 * 10**9, seed=2)
    rec.close()
    rows = store.catalog.sequences()
    assert len(rows) == 2 and rec.stats.samples_paused >= 6 * (12 * len(CAMS) + 100 + 50)
    for row in rows:
        times = [kf.timestamp_ns for kf in SequenceReader(store.path_of(row)).keyframes(with_images=False)]
        assert times and not any(T0 + 10 * 10**9 <= t < T0 + 20 * 10**9 for t in times)


def test_while_parked_keeps_recording(tmp_path):
    store = Store(tmp_path / "s", quota_bytes=10**9)
    rec = Recorder(store, CAMS, RecorderSettings(duration_s=60.0))
    ParkPause(rec, while_parked=True).feed(PARK)
    drive(rec, 6.0)
    rec.close()
    assert not rec.paused and rec.stats.samples_paused == 0 and store.catalog.sequences()[0].keyframes == 12


def _record_a_parked_spell(tmp_path, while_parked):
    cfg = load_config(env={}, overrides=[f"store.root={tmp_path}/store", "sim.preset=tiny", "sim.speed=20",
                                         "sim.scenario=drive:20,parked:60,drive:20", "sequence.duration_s=10",
                                         f"record.while_parked={str(while_parked).lower()}"])
    session = open_session(cfg)
    vehicle = session.sources["sim"]
    stop = threading.Event()
    t = threading.Thread(target=run_session, args=(session, stop))
    t.start()
    deadline = time.monotonic() + 120  # the first 80 simulated seconds take 4 s at speed 20
    try:
        while vehicle.segments < 2:  # the drive and the parked minute are over
            assert time.monotonic() < deadline and t.is_alive()
            time.sleep(0.05)
    finally:
        stop.set()
        t.join()
    rows = session.store.catalog.sequences()
    session.store.close()
    return vehicle, rows


def test_the_simulated_vehicle_records_its_drive_and_renders_nothing_in_park(tmp_path):
    vehicle, rows = _record_a_parked_spell(tmp_path / "a", while_parked=False)
    kept, kept_rows = _record_a_parked_spell(tmp_path / "b", while_parked=True)
    recorded_s = sum(r.keyframes for r in rows) / 2.0
    assert 15 <= recorded_s <= 22  # the first drive (and a moment of the second); not the parked minute
    assert sum(r.keyframes for r in kept_rows) / 2.0 >= 60  # kept on: the parked minute is in the store
    assert vehicle.frames < kept.frames / 2


def test_the_parked_sim_keeps_its_own_pace_only_while_recording_is_paused():
    """A parked car's bus talks at its own rate: at sim.speed the parked sim decoded that many times more CAN
    than a parked car sends, and took the core the step was parked for (docs/training.md, CPU threads)."""
    from edge_omen.record.sim_source import SimulatedVehicle

    def spell_s(paused):
        cfg = load_config(env={}, overrides=["sim.preset=tiny", "sim.speed=1000", "sim.parked_speed=5",
                                             "sim.scenario=parked:10"])
        vehicle = SimulatedVehicle(cfg, lambda f: None, lambda f: None, lambda p: None, wants_frames=lambda: not paused)
        stop = threading.Event()
        t = threading.Thread(target=vehicle.run, args=(stop,))
        t0 = time.monotonic()
        t.start()
        try:
            while vehicle.segments < 1:  # the ten parked seconds are over
                assert time.monotonic() - t0 < 60 and t.is_alive()
                time.sleep(0.01)
            return time.monotonic() - t0
        finally:
            stop.set()
            t.join()

    assert spell_s(paused=True) >= 10 / 5 * 0.95  # two wall seconds at the parked pace
    assert spell_s(paused=False) < 1.5  # recording: sim.speed holds (ten seconds would take 0.01 s of waiting)
