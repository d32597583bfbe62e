import dataclasses
import json
import shutil
import subprocess
import time

import pytest

from edge_omen.cli.jobs import job_text
from edge_omen.cli.output import human_bytes
from edge_omen.cli.status import _text as status_text
from edge_omen.config import load_config
from edge_omen.daemon.control import request
from edge_omen.daemon.notify import Notifier
from edge_omen.daemon.service import Daemon, Trainer
from edge_omen.errors import EXIT_INTERRUPTED
from edge_omen.packs import keys
from edge_omen.packs.build import PayloadFile, build_pack, push
from edge_omen.sim.generate import DatasetSpec, generate_dataset
from edge_omen.sim.rig import preset as sim_preset
from edge_omen.store.store import Store
from tiny_models import tiny_checkpoint


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleet")
    list(generate_dataset(DatasetSpec(root / "base", 2, 21, sim_preset("tiny"), classes=("car",), keyframes=4)))
    kp = keys.generate(root / "keys")
    seqs = sorted((root / "base").glob("*.mcap"))
    build_pack(root / "base.pack", kind="base", pack_id="base-1", version=1, key=kp.private_path, classes=("car",),
               files=[PayloadFile(tiny_checkpoint(root / "car.pt"), "model"), PayloadFile(seqs[0], "replay"),
                      PayloadFile(seqs[1], "validation")])
    build_pack(root / "base2.pack", kind="base", pack_id="base-2", version=2, key=kp.private_path, classes=("car",),
               files=[PayloadFile(tiny_checkpoint(root / "car2.pt", seed=5), "model")])
    return {"pack": root / "base.pack", "pack2": root / "base2.pack", "pub": kp.public_path}


def wait_for(cond, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


def test_start_provision_status_metrics_and_stop(daemon_config, notify_socket, fleet, tmp_path):
    cfg, sets = daemon_config
    path, sock = notify_socket
    shutil.copy(fleet["pub"], cfg.packs.trust_dir / fleet["pub"].name)
    d = Daemon(cfg, None, sets, notifier=Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"}))
    d.start()
    try:
        assert sock.recv(4096).decode().startswith("READY=1\nSTATUS=recording")
        push(fleet["pack"], cfg.packs.inbox)
        d.tick()  # takes the pack in and provisions the vehicle with its model
        assert d.registry.active_version() == "v0001" and d.registry.active().classes == ("car",)
        assert json.loads((cfg.packs.outbox / "base-1.json").read_text())["state"] == "committed"
        assert wait_for(lambda: d.session.vehicle_state is not None and d.session.vehicle_state.gear == "P")
        d.tick()
        status = request(cfg.paths.state_dir / "control.sock", "status")
        assert status["model"] == {"version": "v0001", "classes": ["car"]}
        assert status["buffer"] == {"size": 1, "target": 30} and status["parked"]["parked"]
        assert any("provisioned pack=base-1" in e for e in status["events"])
        metrics = cfg.daemon.metrics_file.read_text()
        assert "edge_omen_model_version 1" in metrics and "edge_omen_buffer_sequences 1" in metrics
        msgs = []
        while True:
            try:
                msgs.append(sock.recv(4096).decode())
            except TimeoutError:
                break
            if len(msgs) > 3:
                break
        assert "WATCHDOG=1" in msgs and any(m.startswith("STATUS=recording") and "model v0001" in m for m in msgs)
        d.handle_exit(15, None)  # what SIGTERM calls
        assert d.stop_event.is_set()
    finally:
        d.shutdown()
    assert any(m.startswith("STOPPING=1") for m in [sock.recv(4096).decode()])
    with Store.from_config(cfg) as store:
        assert [r.state for r in store.catalog.sequences()] == ["complete"] * store.catalog.count()  # flushed
        assert store.catalog.count() >= 3  # 2 from the pack + what was recorded


def test_a_model_no_rollback_goes_to_leaves_the_disk(daemon_config, fleet, tmp_path):
    cfg, sets = daemon_config
    sets = [*sets, "daemon.keep_models=0"]
    shutil.copy(fleet["pub"], cfg.packs.trust_dir / fleet["pub"].name)
    d = Daemon(load_config(env={}, overrides=sets), None, sets, notifier=Notifier({}))
    d.start()
    try:
        push(fleet["pack"], cfg.packs.inbox)
        d.tick()
        push(fleet["pack2"], cfg.packs.inbox)
        d.tick()  # re-provisioned: v0001 is no one's rollback target with keep_models = 0
        assert d.registry.active_version() == "v0002" and [s.version for s in d.registry.slots()] == ["v0002"]
        assert not (cfg.paths.state_dir / "models" / "v0001").exists()
        assert any("model_removed version=v0001" in e for e in d.events)
        disk = d.status()["disk"]
        size = sum(f.stat().st_size for f in (cfg.paths.state_dir / "models").rglob("*") if f.is_file())
        assert disk["models"] == {"versions": 1, "bytes": size, "keep": 0} and disk["jobs_bytes"] == 0
        assert f"models 1 version, {human_bytes(size)} (keeps the active and 0 earlier)" in status_text(
            {"daemon": "running", **d.status()})
    finally:
        d.shutdown()


def test_a_rejected_pack_shows_in_status_and_outbox(daemon_config, fleet, tmp_path):
    cfg, sets = daemon_config
    d = Daemon(cfg, None, sets, notifier=Notifier({}))
    d.start()  # the trust store is empty: the pack's key is unknown
    try:
        push(fleet["pack"], cfg.packs.inbox)
        d.tick()
        assert d.registry.active_version() is None
        st = d.status()
        assert st["last_rejection"]["code"] == "unknown_key"
        assert json.loads((cfg.packs.outbox / "rejected-base.pack.json").read_text())["code"] == "unknown_key"
        assert (cfg.packs.quarantine_dir / "base.pack.reason.json").exists()
    finally:
        d.shutdown()


def test_refusal_reports_stay_within_their_bound(daemon_config):
    """Whoever can write the inbox picks the file names; while no transport collects the outbox, only
    the newest packs.outbox_max_rejections reports of refused files stay, and other reports are untouched."""
    cfg, sets = daemon_config
    cfg = dataclasses.replace(cfg, packs=dataclasses.replace(cfg.packs, outbox_max_rejections=2))
    cfg.packs.outbox.mkdir(parents=True, exist_ok=True)
    (cfg.packs.outbox / "pack-1.json").write_text("{}")  # an accepted pack's report
    d = Daemon(cfg, None, sets, notifier=Notifier({}))
    d.start()
    try:
        cfg.packs.inbox.mkdir(parents=True, exist_ok=True)
        for i in range(4):
            (cfg.packs.inbox / f"junk-{i}.pack").write_bytes(b"not a pack %d " % i * 100)
            d.tick()
        assert sorted(p.name for p in cfg.packs.outbox.iterdir()) == [
            "pack-1.json", "rejected-junk-2.pack.json", "rejected-junk-3.pack.json"]
        assert json.loads((cfg.packs.outbox / "rejected-junk-3.pack.json").read_text())["code"] == "not_a_pack"
    finally:
        d.shutdown()


def test_a_machine_fault_in_the_loop_does_not_stop_the_daemon(daemon_config, caplog, monkeypatch):
    """An OSError no check named first (the inbox became unlistable: permissions as root cannot be
    taken away in-process, so the fault is injected) is a tick failure like the others, not a crash."""
    cfg, sets = daemon_config
    caplog.set_level("INFO", logger="edge_omen.daemon")
    d = Daemon(cfg, None, sets, notifier=Notifier({}))
    d.start()
    try:
        def denied():
            raise PermissionError(13, "Permission denied", str(cfg.packs.inbox))

        monkeypatch.setattr(d, "_take_inbox", denied)
        for _ in range(2):
            d.guarded_tick()
        assert caplog.text.count("event=tick_failed") == 1
        assert d.status()["error"] == f"Permission denied ({cfg.packs.inbox})"
        monkeypatch.undo()
        d.guarded_tick()
        assert d.status()["error"] is None and "event=tick_recovered" in caplog.text
    finally:
        d.shutdown()


def test_a_fault_that_persists_is_logged_once_and_shown_until_it_clears(daemon_config, fleet, caplog):
    cfg, sets = daemon_config
    caplog.set_level("INFO", logger="edge_omen.daemon")
    trust = cfg.packs.trust_dir
    shutil.rmtree(trust)  # packs wait in the inbox: the trust store is gone
    d = Daemon(cfg, None, sets, notifier=Notifier({}))
    d.start()
    try:
        push(fleet["pack"], cfg.packs.inbox)
        for _ in range(3):
            d.guarded_tick()
        assert caplog.text.count("event=tick_failed") == 1 and "trust store not found" in d.status()["error"]
        assert (cfg.packs.inbox / fleet["pack"].name).exists()  # the pack is kept for later
        trust.mkdir()
        shutil.copy(fleet["pub"], trust / fleet["pub"].name)
        d.guarded_tick()
        assert d.status()["error"] is None and "event=tick_recovered" in caplog.text
        assert d.registry.active_version() == "v0001"
    finally:
        d.shutdown()


def test_a_trainer_that_keeps_dying_fails_its_job_with_the_reason(daemon_config, caplog):
    """A crash is resumed like a preemption; the third in a row (daemon.max_trainer_crashes) fails the
    job and says so, where before every parked hour went to one more try. A trainer that stopped when
    asked in between resets the count."""
    cfg, sets = daemon_config
    caplog.set_level("INFO", logger="edge_omen.daemon")
    d = Daemon(cfg, None, sets, notifier=Notifier({}))
    d.start()
    try:
        d.store.catalog.db.execute(
            "INSERT INTO packs (pack_id, issuer, version, kind, state, classes, manifest, file_sha256, received_ns) "
            "VALUES ('ped-1', 'fleet', 2, 'class', 'queued', '[\"car\", \"pedestrian\"]', '{}', '', 0)")
        job = d.jobs.create("ped-1")

        def trainer_exits(code):
            d.jobs.start(job.id, pid=1)
            d.jobs.update(job.id, phase="stage1")
            if code == EXIT_INTERRUPTED:  # what a trainer that stops when asked writes before it exits
                d.jobs.update(job.id, state="preempted", pid=None)
            d._trainer_exited(Trainer(job.id, None, time.monotonic()), code)
            return d.jobs.get(job.id)

        assert [trainer_exits(c).state for c in (-9, 1, EXIT_INTERRUPTED, -9, -9)] == ["preempted"] * 5
        assert d.jobs.get(job.id).crashes == 2
        failed = trainer_exits(-9)
        assert failed.state == "failed" and failed.crashes == 3
        assert failed.result["reason"].startswith("the trainer died 3 times in a row without saying why (last: "
                                                  "killed by a signal, phase stage1)")
        report = json.loads((cfg.packs.outbox / "ped-1.json").read_text())
        assert report["state"] == "failed" and report["reason"] == failed.result["reason"]
        assert d.store.catalog.db.execute("SELECT state FROM packs WHERE pack_id = 'ped-1'").fetchone()[0] == "failed"
        assert "event=job_failed job=1 crashes=3" in caplog.text and d.jobs.next_runnable() is None
        assert "attempts 6 (3 ended in a crash)" in job_text(dataclasses.asdict(failed))
    finally:
        d.shutdown()


def test_a_new_job_does_not_resume_from_a_forgotten_job_s_work_directory(tmp_path):
    """After a catalog rebuild job ids start again at 1; job-1/ may hold another step's checkpoints."""
    from edge_omen.daemon.jobs import Jobs

    with Store(tmp_path / "st", quota_bytes=10**9) as s:
        s.catalog.db.execute("INSERT INTO packs (pack_id, issuer, version, kind, state, classes, manifest, "
                             "file_sha256, received_ns) VALUES ('p', 'k', 1, 'class', 'queued', '[]', '{}', '', 0)")
        (tmp_path / "jobs" / "job-1" / "step").mkdir(parents=True)
        (tmp_path / "jobs" / "job-1" / "step" / "stage1.ckpt").write_bytes(b"another step's")
        job = Jobs(s, tmp_path / "jobs").create("p")
        assert job.workdir == str(tmp_path / "jobs" / "job-1") and not (tmp_path / "jobs" / "job-1").exists()


def test_systemd_launch_writes_a_request_and_a_stop_file(daemon_config, tmp_path):
    import dataclasses

    from edge_omen.daemon.trainer import REQUEST_FILE, STOP_FILE, control_dir

    cfg, sets = daemon_config
    cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, trainer_launch="systemd"))
    d = Daemon(cfg, None, sets, notifier=Notifier({}))
    d.start()
    try:
        d.store.catalog.db.execute("INSERT INTO packs (pack_id, issuer, version, kind, state, classes, manifest, "
                                   "file_sha256, received_ns) VALUES ('p', 'k', 2, 'class', 'queued', '[]', '{}', '', 0)")
        job = d.jobs.create("p")
        d._launch(job.id)
        ctl = control_dir(cfg)
        assert (ctl / REQUEST_FILE).read_text() == f"{job.id}\n"
        assert d._unit_exit(d.trainer) is None  # requested, not started yet
        (ctl / REQUEST_FILE).unlink()  # as the unit's trainer does once it has marked the job running
        stand_in = subprocess.Popen(["sleep", "60"])  # the unit's trainer process
        d.jobs.start(job.id, stand_in.pid)
        assert d._unit_exit(d.trainer) is None  # running
        d._preempt("test")
        assert stand_in.wait(timeout=10) == -15  # SIGTERM reached it
        assert (ctl / STOP_FILE).read_text() == f"{job.id}\n"
        d.jobs.update(job.id, state="preempted", pid=None)
        assert d._unit_exit(d.trainer) == 75
    finally:
        d.trainer = None
        d.shutdown()


def test_keyframes_skipped_for_want_of_a_pose_are_said_once(daemon_config, tmp_path, caplog, make_video):
    """Odometry from a DBC whose signals the CAN log does not carry: no pose, so no keyframe. The daemon
    says so once (with the hint), counts it in its metrics and its status, and keeps recording."""
    from edge_omen.cli.status import _text
    from edge_omen.config import load_config

    caplog.set_level("INFO", logger="edge_omen.daemon")
    _, sets = daemon_config
    video = make_video(tmp_path / "front.avi", frames=60, step=4)
    can = tmp_path / "can.log"
    can.write_text("".join(f"({1735745033 + i * 0.1:.6f}) can0 123#0011223344556677\n" for i in range(40)))
    toml = tmp_path / "vehicle.toml"
    toml.write_text(f'[record]\nsource = "sensors"\n[[record.cameras]]\nname = "CAM_FRONT"\nsource = "file:{video}"\n'
                    'width = 80\nheight = 60\nK = [60.0, 0.0, 40.0, 0.0, 60.0, 30.0, 0.0, 0.0, 1.0]\n'
                    'translation = [1.5, 0.0, 1.6]\n'
                    f'[can]\ninterface = "replay"\nreplay_log = "{can}"\n[pose]\nsource = "odometry"\n')
    cfg = load_config(toml, env={}, overrides=sets)
    d = Daemon(cfg, toml, sets, notifier=Notifier({}))
    d.start()
    try:
        def skipped():
            d.tick()
            return d.session.recorder.stats.keyframes_no_pose >= 2
        assert wait_for(skipped, timeout=60)
        for _ in range(5):
            d.tick()
        d._write_metrics(d.rule.evaluate(d.session.vehicle_state, d.clock()))
        status = d.status()
    finally:
        d.shutdown()
    warned = [r for r in caplog.records if "keyframes_skipped" in r.getMessage()]
    assert [r.levelname for r in warned] == ["WARNING"]  # once, though every tick since saw the count grow
    assert "pose_source=odometry" in warned[0].getMessage() and "speed and yaw-rate signals" in warned[0].getMessage()
    assert status["recording"]["keyframes"] == 0 and "SKIPPED" in _text({"daemon": "running", **status})
    no_pose = [line for line in cfg.daemon.metrics_file.read_text().splitlines()
               if line.startswith('edge_omen_recorder_keyframes_skipped_total{why="no_pose"}')]
    assert len(no_pose) == 1 and float(no_pose[0].split()[-1]) >= 2
