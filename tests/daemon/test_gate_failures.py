"""A step whose model fails its gate or its trial is rolled back: the old model stays active, and the
reason is in the job, the registry, the status and the outbox. The step itself is not rerun: the job
is set at the gate (or trial) with a staged model, as a trainer restarted at that phase finds it."""

import dataclasses
import json
import threading

import pytest

from edge_omen.config import load_config
from edge_omen.errors import EXIT_INTERRUPTED
from edge_omen.daemon.jobs import Jobs
from edge_omen.daemon.registry import Registry
from edge_omen.cli.jobs import job_text
from edge_omen.cli.status import offline_status as offline_snapshot
from edge_omen.daemon.trainer import run_job
from edge_omen.sim.generate import DatasetSpec, generate_dataset
from edge_omen.sim.rig import preset as sim_preset
from edge_omen.store.store import Store
from tiny_models import tiny_checkpoint


@pytest.fixture
def vehicle(tmp_path):
    state = tmp_path / "state"
    sets = [f"paths.state_dir={state}", f"store.root={state}/store", f"packs.outbox={state}/outbox",
            "daemon.trial_sequences=1"]
    cfg = load_config(env={}, overrides=sets)
    data = tmp_path / "data"
    list(generate_dataset(DatasetSpec(data / "car", 1, 51, sim_preset("tiny"), classes=("car",), keyframes=6)))
    list(generate_dataset(DatasetSpec(data / "ped", 1, 52, sim_preset("tiny"), classes=("pedestrian",), keyframes=6)))
    store = Store.from_config(cfg)
    for p in sorted(data.glob("*/*.mcap")):
        row = store.add_file(p, source="pack" if "ped" in str(p) else "sim")
        store.pin(row.id, "validation", "p")
    store.catalog.db.execute("INSERT INTO packs (pack_id, issuer, version, kind, state, classes, manifest, "
                             "file_sha256, received_ns, queued_ns) VALUES ('ped-1', 'k', 2, 'class', 'queued', "
                             "'[]', ?, '', 0, 0)", (json.dumps({"new_classes": [{"name": "pedestrian"}],
                                                                 "files": []}),))
    reg = Registry(state / "models")
    reg.commit(reg.stage(tiny_checkpoint(tmp_path / "car.pt"), source={"pack": "base"}).version)
    staged = reg.stage(tiny_checkpoint(tmp_path / "new.pt", ("car", "pedestrian"), seed=3), source={}, parent="v0001")
    jobs = Jobs(store, state / "jobs")
    job = jobs.create("ped-1")
    yield cfg, store, reg, jobs, job, staged
    store.close()


def test_gate_failure_rolls_back(vehicle):
    cfg, store, reg, jobs, job, staged = vehicle
    jobs.update(job.id, phase="gate", model=staged.version,
                result={"step": {"buffer": [], "peak_rss_mb": 812.4, "device": "cuda:0", "device_peak_mb": 2310.7,
                                  "memory_plan": {"stage1": {
                    "micro_batch_size": 1, "batch_size": 2, "floor_mb": 700.2, "predicted_mb": 790.6, "budget_mb": 900.0}}}})
    assert run_job(cfg, job.id, threading.Event()) == 1
    job = jobs.get(job.id)
    assert job.state == "failed" and "gate:" in job.result["reason"] and "new class pedestrian" in job.result["reason"]
    assert reg.active_version() == "v0001" and reg.slot(staged.version).state == "REJECTED"
    assert "gate" in reg.slot(staged.version).reason
    out = json.loads((cfg.packs.outbox / "ped-1.json").read_text())
    assert out["state"] == "failed" and out["gate"]["passed"] is False
    snap = offline_snapshot(cfg)
    assert snap["model"]["version"] == "v0001" and snap["last_job"]["state"] == "failed"
    assert snap["last_job"]["reason"].startswith("gate:")
    # and an operator reads it without parsing a dict: the reason, the gate's table, its seconds
    shown = job_text(dataclasses.asdict(job))
    g = job.result["gate"]
    assert shown.startswith(f"job {job.id} for pack ped-1: failed, model {staged.version}\n")
    assert f"reason: {job.result['reason']}" in shown and "gate: failed" in shown
    assert f"car               {g['old']['car']['before']:.3f}         {g['old']['car']['after']:.3f}" in shown
    assert f"pedestrian (new)  -             {g['new']['pedestrian']:.3f}" in shown
    assert f"gate   {g['seconds']:.1f}" in shown and "trial" not in shown
    assert "peak RSS of the step: 812 MB, on cuda:0 (at most 2311 MB allocated there)\nmemory plan of stage1: micro-batch 1 of 2, floor 700 MB, " \
           "predicted 791 MB of the 900 MB budget\n" in shown


def _biased(path, classes, bias):
    """A tiny model whose every anchor is (bias > 0) or is not (bias < 0) a confident detection."""
    import torch

    from edge_omen.model.checkpoint import CheckpointMeta, save_checkpoint
    from edge_omen.model.config import preset
    from edge_omen.model.decoder import CNS
    from edge_omen.model.sparse_drive import SparseDrive

    torch.manual_seed(0)
    model = SparseDrive(preset("tiny"), list(classes))
    with torch.no_grad():
        for layer in model.layers:
            layer.refine.cls[-1].bias.fill_(bias)
            layer.refine.quality[-1].bias[CNS] = bias
    save_checkpoint(path, model, CheckpointMeta(list(classes), {}))
    return path


def test_trial_failure_rolls_back(vehicle, tmp_path):
    cfg, store, reg, jobs, job, _ = vehicle
    # the active model sees cars everywhere; the new one sees nothing: it cannot agree
    seeing = reg.stage(_biased(tmp_path / "seeing.pt", ("car",), 3.0), source={}, parent="v0001")
    reg.commit(seeing.version)
    staged = reg.stage(_biased(tmp_path / "blind.pt", ("car", "pedestrian"), -8.0), source={}, parent=seeing.version)
    strict = load_config(env={}, overrides=[f"paths.state_dir={cfg.paths.state_dir}", f"store.root={cfg.store.root}",
                                            f"packs.outbox={cfg.packs.outbox}", "daemon.trial_sequences=1",
                                            "daemon.trial_min_agreement=0.5", "daemon.trial_max_latency_ratio=10"])
    reg.mark(staged.version, "TRIAL")
    jobs.update(job.id, phase="trial", model=staged.version, result={"step": {"buffer": []}})
    assert run_job(strict, job.id, threading.Event()) == 1
    job = jobs.get(job.id)
    assert job.state == "failed" and job.result["reason"].startswith("trial: the new model agrees on 0%")
    assert reg.active_version() == seeing.version and reg.slot(staged.version).state == "ROLLED_BACK"
    assert json.loads((cfg.packs.outbox / "ped-1.json").read_text())["trial"]["keyframes"] == 6
    tr = job.result["trial"]
    shown = job_text(dataclasses.asdict(job))
    assert "trial: failed on 6 recent keyframes\n" in shown and f"agrees on 0% of its {tr['compared']} confident" in shown
    assert f"  - {tr['reasons'][0]}" in shown and "gate:" not in shown


class StopAfter(threading.Event):
    """A stop request that arrives after `n` looks at it: in the middle of a pass, deterministically."""

    def __init__(self, n):
        super().__init__()
        self.n = n

    def is_set(self):
        self.n -= 1
        return self.n < 0 or super().is_set()


@pytest.mark.parametrize("phase", ["gate", "trial"])
def test_a_stop_request_during_the_gate_or_trial_preempts_it_and_the_job_starts_it_over(vehicle, phase):
    """The vehicle starts to drive mid-gate: the trainer must stop within a keyframe, not run the gate to
    its end (and be killed at daemon.preempt_timeout_s); resumed, the phase runs again whole."""
    cfg, store, reg, jobs, job, staged = vehicle
    if phase == "trial":
        reg.mark(staged.version, "TRIAL")
    jobs.update(job.id, phase=phase, model=staged.version, result={"step": {"buffer": []}})
    assert run_job(cfg, job.id, StopAfter(3)) == EXIT_INTERRUPTED
    stopped = jobs.get(job.id)
    assert (stopped.state, stopped.phase, stopped.pid) == ("preempted", phase, None)
    assert 0 < stopped.progress < 1
    assert reg.active_version() == "v0001" and reg.slot(staged.version).state == ("STAGED" if phase == "gate" else "TRIAL")
    assert not (cfg.packs.outbox / "ped-1.json").exists()
    code = run_job(cfg, job.id, threading.Event())
    job = jobs.get(job.id)
    if phase == "gate":  # the tiny new model fails its gate, as above, after the whole of it
        assert code == 1 and job.result["gate"]["keyframes"] == 6 + 12  # active: the car set; new: car + pedestrian
    else:  # the relaxed trial of one recorded sequence passes
        assert code == 0 and job.state == "done" and job.result["trial"]["keyframes"] == 6


def test_a_configured_gpu_the_vehicle_lacks_fails_the_job_and_keeps_the_model(vehicle, monkeypatch):
    import torch

    cfg, store, reg, jobs, job, staged = vehicle
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    gpu = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, trainer_device="cuda"))
    jobs.update(job.id, phase="gate", model=staged.version, result={"step": {"buffer": []}})
    assert run_job(gpu, job.id, threading.Event()) == 1
    job = jobs.get(job.id)
    reason = job.result["reason"]
    assert job.state == "failed" and reason.startswith("daemon.trainer_device cuda: no CUDA GPU is usable here"), reason
    assert 'set daemon.trainer_device = "cpu"' in reason
    assert "gate" not in job.result and reg.active_version() == "v0001"
    assert json.loads((cfg.packs.outbox / "ped-1.json").read_text())["state"] == "failed"


def test_a_gpu_that_runs_out_of_memory_in_the_gate_fails_the_job_in_one_line_and_keeps_the_model(vehicle,
                                                                                                  monkeypatch):
    """Training halves its micro-batch when the GPU runs out (tests/train/test_device.py); the gate and the
    trial have no smaller way to run, so the job fails with torch's first line and the vehicle drives on."""
    import torch

    import edge_omen.daemon.trainer as trainer

    def gate(*args, **kwargs):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 MiB. GPU 0 has a total capacity "
                                     "of 7.60 GiB of which 3.12 MiB is free.\nOf the allocated memory 5.2 GiB ...")

    monkeypatch.setattr(trainer, "gate", gate)
    cfg, store, reg, jobs, job, staged = vehicle
    jobs.update(job.id, phase="gate", model=staged.version, result={"step": {"buffer": []}})
    assert run_job(cfg, job.id, threading.Event()) == 1
    job = jobs.get(job.id)
    reason = job.result["reason"]
    assert job.state == "failed" and reason.startswith("out of memory during the job's gate: CUDA out of memory. "
                                                       "Tried to allocate 20.00 MiB"), reason
    assert "\n" not in reason and "daemon.trainer_device_memory_mb" in reason
    assert reg.active_version() == "v0001"
    assert json.loads((cfg.packs.outbox / "ped-1.json").read_text())["state"] == "failed"
