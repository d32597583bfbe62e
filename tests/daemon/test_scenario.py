"""The whole story on the simulated vehicle: drive, provision, a class pack arrives while driving, the
vehicle parks, the step runs in the trainer (interrupted once by driving off and once by a crash, and
resumed both times), gate, trial, commit, new buffer; then it drives again."""

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from edge_omen.config import load_config
from edge_omen.continual.masks import ground_truth_masks
from edge_omen.daemon.notify import Notifier
from edge_omen.daemon.service import Daemon
from edge_omen.model.checkpoint import read_meta
from edge_omen.packs import keys
from edge_omen.packs.build import PayloadFile, build_pack, push
from edge_omen.packs.manifest import NewClass
from edge_omen.sim.generate import DatasetSpec, generate_dataset
from edge_omen.sim.rig import preset as sim_preset
from edge_omen.store.store import file_sha256
from tiny_models import tiny_checkpoint


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleet")
    tiny = sim_preset("tiny")
    base = sorted(Path(s.path) for s in generate_dataset(DatasetSpec(root / "base", 2, 41, tiny, classes=("car",),
                                                                     keyframes=8)))
    ped = sorted(Path(s.path) for s in generate_dataset(DatasetSpec(root / "ped", 3, 42, tiny,
                                                                    classes=("pedestrian",), keyframes=8)))
    (root / "masks").mkdir()
    masks = [ground_truth_masks(p, ["car"], root / "masks" / f"{file_sha256(p)}.npz") for p in ped[:2]]
    kp = keys.generate(root / "keys")
    build_pack(root / "base.pack", kind="base", pack_id="base-1", version=1, key=kp.private_path, classes=("car",),
               files=[PayloadFile(tiny_checkpoint(root / "car.pt"), "model"), PayloadFile(base[0], "replay"),
                      PayloadFile(base[1], "validation")])
    build_pack(root / "ped.pack", kind="class", pack_id="ped-1", version=2, key=kp.private_path, classes=("car",),
               new_classes=(NewClass("pedestrian", "PEDESTRIAN"),),
               files=[PayloadFile(ped[0], "train"), PayloadFile(ped[1], "train"), PayloadFile(ped[2], "validation")]
               + [PayloadFile(m, "masks", sequence_sha256=m.stem) for m in masks],
               training={"epochs_stage1": 1, "epochs_stage2": 1})
    return {"root": root, "pub": kp.public_path}


def wait_for(what, cond, timeout=240.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_drive_park_pack_step_commit_drive(tmp_path, fleet):
    state = tmp_path / "state"
    sets = [f"paths.state_dir={state}", f"store.root={state}/store", f"packs.inbox={state}/inbox",
            f"packs.trust_dir={tmp_path}/trust", f"packs.quarantine_dir={state}/quarantine",
            f"packs.outbox={state}/outbox", f"daemon.metrics_file={state}/m.prom", "sim.preset=tiny",
            "sim.speed=10", "sim.scenario=drive:30,parked:3600,drive:60,parked:3600,drive:3600",
            "sequence.duration_s=6", "daemon.hold_s=0", "daemon.power=any", "daemon.tick_s=0.1",
            "daemon.replay_size=3", "daemon.gate_min_new_map_f=0", "daemon.gate_max_fpp=100",
            "daemon.trial_min_agreement=0", "daemon.trial_max_latency_ratio=10", "daemon.trial_sequences=1"]
    (tmp_path / "trust").mkdir()
    (tmp_path / "trust" / fleet["pub"].name).write_bytes(fleet["pub"].read_bytes())
    cfg = load_config(env={}, overrides=sets)
    d = Daemon(cfg, None, sets, notifier=Notifier({}))
    d.start()
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            d.tick()
            stop.wait(0.1)

    t = threading.Thread(target=loop)
    t.start()
    vehicle = d.session.sources["sim"]
    try:
        # drive: recording, not parked
        wait_for("driving", lambda: d.session.vehicle_state is not None and d.session.vehicle_state.gear == "D")
        push(fleet["root"] / "base.pack", cfg.packs.inbox)
        wait_for("provisioning", lambda: d.registry.active_version() == "v0001")
        push(fleet["root"] / "ped.pack", cfg.packs.inbox)
        wait_for("the job", lambda: d.jobs.all() and d.jobs.all()[0].state in ("queued", "running"))
        st = d.status()
        assert not st["parked"]["parked"] and st["job"] is None  # driving: the step waits
        # the vehicle parks: the trainer starts
        wait_for("the step to start", lambda: d.jobs.all()[0].state == "running" and d.jobs.all()[0].phase)
        wait_for("training", lambda: d.jobs.get(1).phase in ("stage1", "stage2"))
        # counted before the drive, not at preemption: on a busy machine the trainer can take most of the
        # 6-s drive to stop, and the frames after that moment may be none
        frames = d.session.recorder.stats.frames_written
        vehicle.next_segment()  # the driver drives off mid-step
        wait_for("preemption", lambda: d.jobs.get(1).state == "preempted")
        assert any("trainer_preempted" in e and "no longer parked" in e for e in d.events)
        wait_for("the step to resume", lambda: d.jobs.get(1).state == "running" and d.jobs.get(1).attempts == 2)
        # parked again: recording pauses (the drive's frames are in), the vehicle is still listened to
        assert d.session.recorder.stats.frames_written > frames and d.session.recorder.paused
        assert "recording paused (in park)" in d.status_line() and any("recording_paused" in e for e in d.events)
        frames, heard = d.session.recorder.stats.frames_written, d.session.vehicle_state.t_ns
        pid = d.jobs.get(1).pid
        os.kill(pid, signal.SIGKILL)  # the trainer crashes (an OOM kill, say)
        wait_for("a resumed trainer", lambda: d.jobs.get(1).attempts == 3 or d.jobs.get(1).state == "done")
        assert d.session.vehicle_state.t_ns > heard and d.session.recorder.stats.samples_paused > 0
        assert d.session.recorder.stats.frames_written == frames  # nothing recorded in park
        wait_for("the commit", lambda: d.jobs.get(1).state in ("done", "failed"), timeout=600)
        job = d.jobs.get(1)
        assert job.state == "done", job.result
        assert job.result["step"]["device"] == "cpu" and job.result["step"]["peak_rss_mb"] > 100
        assert d.registry.active_version() == job.model == "v0002"
        assert read_meta(d.registry.model_path("v0002")).classes == ["car", "pedestrian"]
        active = json.loads((state / "models" / "active.json").read_text())
        assert active["version"] == "v0002" and active["classes"] == ["car", "pedestrian"]
        slot = d.registry.slot("v0002")
        assert slot.state == "COMMITTED" and "gate" in slot.scores and "trial" in slot.scores
        buffer = {p.sequence_id for p in d.store.catalog.pins(reason="replay")}
        assert 1 <= len(buffer) <= 3 and all(p.ref == "v0002" for p in d.store.catalog.pins(reason="replay"))
        labelled = [ls for ls in d.store.label_sets() if ls.name == "pseudo"]
        assert len(labelled) == 2 and all(ls.producer["job"] == 1 for ls in labelled)
        # what only the step needed is gone: the pack's pins, its masks, the job's checkpoints (the trainer
        # removes the files after it has marked the job done)
        wait_for("the trainer to exit", lambda: any("trainer_done" in e for e in d.events), timeout=60)
        assert d.store.catalog.pins(reason="pack") == [] and len(d.store.catalog.pins(reason="validation")) == 2
        assert not (state / "store" / "packs").exists() or not list((state / "store" / "packs").iterdir())
        assert not Path(job.workdir).exists()  # (the base pack's model went when it was staged)
        report = json.loads((state / "outbox" / "ped-1.json").read_text())
        assert report["state"] == "committed" and report["model"] == "v0002" and "gate" in report
        # and drives on
        vehicle.next_segment()
        wait_for("driving again", lambda: d.session.vehicle_state.gear == "D", timeout=60)
        recorded = d.session.recorder.stats.sequences_finished
        wait_for("recording", lambda: d.session.recorder.stats.sequences_finished > recorded, timeout=60)
    finally:
        stop.set()
        t.join()
        d.shutdown()
