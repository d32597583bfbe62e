"""The real thing: `edge-omen record` on the simulated vehicle, stopped cleanly and killed with SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

from edge_omen.sequence.map_points import lane_points
from edge_omen.sequence.reader import SequenceReader
from edge_omen.store.reconcile import reconcile
from edge_omen.store.store import Store
from store_helpers import assert_consistent, damage_page


def _cmd(root, *extra, speed=8):
    return [sys.executable, "-m", "edge_omen", "--set", f"store.root={root}", "--set", "sim.preset=tiny",
            "--set", f"sim.speed={speed}", "--set", "sequence.duration_s=4", "--set", "sim.segment_s=60", *extra]


def test_record_for_a_while_then_stop_cleanly(tmp_path):
    proc = subprocess.run(_cmd(tmp_path / "st", "record", "--duration", "2.5", "--json"), capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(proc.stdout)["stats"]
    assert stats["sequences_finished"] >= 2 and stats["frames_dropped"] == 0 and stats["disk_errors"] == 0
    store = Store(tmp_path / "st", quota_bytes=10**9)
    rows = store.catalog.sequences()
    assert [r.state for r in rows] == ["complete"] * len(rows)
    # 4 s at 2 Hz: a whole sequence holds 8 keyframes, never more; the first can hold one less when the
    # simulated world (at 8x) gets ahead of the recorder's start on a loaded machine (seen once in a full test run)
    assert max(r.keyframes for r in rows) == 8 and min(r.keyframes for r in rows[:-1]) >= 7
    assert rows[0].source == "sim" and rows[0].sim_version is not None
    kf = next(iter(SequenceReader(store.path_of(rows[0])).keyframes()))
    assert set(kf.images) == {"CAM_FRONT", "CAM_BACK"}
    for row in rows:  # the simulated world's map comes with every drive, and the ego is on its roads
        for kf in SequenceReader(store.path_of(row)).keyframes(with_images=False):
            points = lane_points(kf.lane_map)
            assert len(points) > 10
            ego = np.asarray(kf.ego_pose.translation[:2])
            assert np.linalg.norm(points[:, :2] - ego, axis=1).min() < 4.0  # lane spacing 2 m; a kerb 3 m off
    assert_consistent(store)


def test_sigkill_mid_recording_is_recovered_at_next_start(tmp_path):
    root = tmp_path / "st"
    # at 2x a sequence takes 2 s of wall time: the kill lands well inside the second one
    proc = subprocess.Popen(_cmd(root, "record", speed=2), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # wait until a sequence has finished and the next is under way
        line = proc.stderr.readline()
        if "event=sequence_finished" in line:
            break
        assert line or proc.poll() is None, "the recorder exited early"
    time.sleep(0.9)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    parts = list((root / "sequences").glob("*.mcap.part"))
    assert len(parts) == 1  # the sequence being written when the power went
    store = Store(root, quota_bytes=10**9)
    store.hold_recording_lock()  # the killed recorder's lock went with it
    report = reconcile(store)
    assert [r["id"] for r in report.recovered] == [parts[0].name[: -len(".mcap.part")]]
    assert_consistent(store)
    rows = store.catalog.sequences()
    assert rows[0].integrity == "ok" and rows[-1].id == report.recovered[0]["id"]
    assert len(list(SequenceReader(store.path_of(rows[-1])).keyframes())) == rows[-1].keyframes


def test_a_source_failing_mid_recording_sets_the_exit_code_and_the_summary_says_why(tmp_path, make_video):
    video = make_video(tmp_path / "front.avi", frames=30, step=8)
    log = tmp_path / "can.log"  # frames the vehicle DBC does not know, then a line that does not parse
    log.write_text("(1735745033.000000) can0 123#0011223344556677\n(1735745033.010000) can0 12#zz\n")
    cfg = tmp_path / "vehicle.toml"
    cfg.write_text(f'[store]\nroot = "{tmp_path / "st"}"\n[record]\nsource = "sensors"\n[[record.cameras]]\n'
                   f'name = "CAM_FRONT"\nsource = "file:{video}"\nwidth = 80\nheight = 60\n'
                   'K = [60.0, 0.0, 40.0, 0.0, 60.0, 30.0, 0.0, 0.0, 1.0]\ntranslation = [1.5, 0.0, 1.6]\n'
                   f'[can]\ninterface = "replay"\nreplay_log = "{log}"\n[pose]\nsource = "odometry"\n')
    proc = subprocess.run([sys.executable, "-m", "edge_omen", "--config", str(cfg), "record", "--duration", "2"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 65, proc.stderr  # the CAN source's BadInput
    assert "Traceback" not in proc.stderr
    assert "source failed: can: CAN replay log" in proc.stdout and "malformed at frame 2" in proc.stdout
    assert "without a pose (0 pose samples in from odometry" in proc.stdout


def test_a_damaged_catalog_does_not_stop_recording(tmp_path):
    """On the vehicle nobody is there to run `store recover`: the recorder's start-up moves a catalog that
    fails SQLite's check aside, rebuilds it from the files and the mirror, and records on."""
    root = tmp_path / "st"
    assert subprocess.run(_cmd(root, "record", "--duration", "2.5"), capture_output=True, timeout=120).returncode == 0
    with Store(root, quota_bytes=10**9) as store:
        before = [r.id for r in store.catalog.sequences()]
        store.pin(before[0], "replay", "v1")
    damage_page(root / "catalog.sqlite", 4)  # the sequences table's first page (meta and the schema stay readable)
    proc = subprocess.run(_cmd(root, "record", "--duration", "2.5", "--json"), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "event=catalog_damaged" in proc.stderr and "Traceback" not in proc.stderr
    assert f"event=store_adopting files={len(before)} of={len(before)}" in proc.stderr  # the rebuild said how far
    with Store(root, quota_bytes=10**9) as store:
        rows = [r.id for r in store.catalog.sequences()]
        assert set(before) < set(rows) and [p.sequence_id for p in store.catalog.pins()] == [before[0]]
        assert_consistent(store)
    assert len(list((root / "quarantine").glob("catalog.sqlite.damaged-*"))) == 1


def test_recover_or_a_second_recorder_beside_a_running_one_is_refused(tmp_path, capsys):
    """The running recorder's open sequence is not a torn one: `store recover` would 'recover' it and
    unlink it under the writer. Both are refused, naming the recorder's pid; once it stops, recover runs."""
    from edge_omen.cli import main
    from edge_omen.errors import EXIT_UNAVAILABLE

    root = tmp_path / "st"
    proc = subprocess.Popen(_cmd(root, "record", speed=2), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # a sequence finished: the next is open as .part
            line = proc.stderr.readline()
            if "event=sequence_finished" in line:
                break
            assert line or proc.poll() is None, "the recorder exited early"
        parts = []
        while not parts and time.monotonic() < deadline:  # the next sequence starts with its first keyframe
            time.sleep(0.1)
            parts = list((root / "sequences").glob("*.mcap.part"))
        assert len(parts) == 1
        assert main(["store", "--root", str(root), "recover"]) == EXIT_UNAVAILABLE
        err = capsys.readouterr().err
        assert f"is in use by a running recorder (pid {proc.pid}" in err and "systemctl stop edge-omen" in err
        code = main(["--set", f"store.root={root}", "--set", "sim.preset=tiny", "record", "--duration", "1"])
        assert code == EXIT_UNAVAILABLE and f"pid {proc.pid}" in capsys.readouterr().err
        assert parts[0].exists() and main(["store", "--root", str(root), "ls"]) == 0  # inspection works beside it
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:  # never leave a recorder running after the test
            proc.kill()
            raise
    assert code == 0
    capsys.readouterr()
    assert main(["store", "--root", str(root), "recover", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["recovered"] == []  # the recorder finished its sequence itself
