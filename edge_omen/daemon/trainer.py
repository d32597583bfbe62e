"""The trainer process: runs one job (an incremental step) from start, or from where it stopped.

Runs apart from the daemon (a child process, or the edge-omen-trainer systemd unit with its own memory
cap and idle priority), so an out-of-memory kill or a crash here never touches recording. Phases, in
order, each recorded in the job's row so a restart skips what is done:

    step (pseudo-labels, filter, replay selection, stage 1, stage 2)  -> label sets into the store
    stage (registry slot) -> gate (validation sets) -> trial (shadow on recent drives)
    -> commit and pin the new replay buffer, or reject with the reason

SIGTERM (the vehicle is about to drive): the step checkpoints and the process exits 75 (resumable).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
from pathlib import Path
from typing import Any, Callable

from .. import durable
from ..config import Config
from ..errors import EXIT_INTERRUPTED, EXIT_OK, EdgeOmenError, InputMissing, Interrupted
from ..packs.files import newest_segmenter, pack_dir
from ..store import views
from ..store.labels import LabelSet
from ..store.store import Store
from .gate import gate
from .jobs import Job, Jobs
from .outbox import report
from .registry import Registry
from .trial import trial

log = logging.getLogger("edge_omen.trainer")

EXIT_FAILED = 1  # the job failed for good (recorded in its row); the daemon does not retry it
STEP_PHASES = ("pseudo_label", "filter", "replay_selection", "stage1", "stage2")
DEVICE_MEMORY_KEY = "daemon.trainer_device_memory_mb"


def registry_for(cfg: Config, must_exist: bool = False) -> Registry:
    """The configured model registry. must_exist: refuse to create one (inspection commands: a mistyped
    state_dir is an error, not a new empty registry)."""
    root = cfg.paths.state_dir.expanduser() / "models"
    if must_exist and not root.is_dir():
        raise InputMissing(root, "model registry", "set paths.state_dir to the daemon's state directory; the "
                           "daemon creates STATE_DIR/models when it starts")
    return Registry(root, notify_command=cfg.daemon.notify_command)


def jobs_for(cfg: Config, store: Store) -> Jobs:
    return Jobs(store, cfg.paths.state_dir.expanduser() / "jobs")


def _manifest(store: Store, pack_id: str) -> dict[str, Any]:
    row = store.catalog.db.execute("SELECT manifest FROM packs WHERE pack_id = ?", (pack_id,)).fetchone()
    return json.loads(row[0])


def run_job(cfg: Config, job_id: int, stop: threading.Event) -> int:
    import torch

    from ..continual.masks import masks_directory
    from ..continual.step import StepSpec, run_step
    from ..train.device import resolve_device
    from ..train.device_memory import cap_device_memory, out_of_memory
    from ..train.threads import phase_threads

    adaptive = cfg.daemon.trainer_threads == 0  # follow the cores the vehicle's other processes leave free
    store = Store.from_config(cfg)
    registry = registry_for(cfg)
    jobs = jobs_for(cfg, store)
    job = jobs.get(job_id)
    if job.state != "running":
        job = jobs.start(job_id, os.getpid())
    else:
        job = jobs.update(job_id, pid=os.getpid())
    manifest = _manifest(store, job.pack_id)
    active = registry.active()
    if active is None:
        return _fail(cfg, jobs, job, "no active model: provision the vehicle with a base pack first")
    new_classes = tuple(c["name"] for c in manifest["new_classes"])
    work = Path(job.workdir)
    work.mkdir(parents=True, exist_ok=True)
    progress = _Progress(jobs, job.id)

    def checked(phase: str, between: Callable[[], None]) -> Callable[[float], None]:
        """The gate's and the trial's progress, which is also where their thread count follows the load
        and where they stop when told."""
        def tick(fraction: float) -> None:
            progress(phase, fraction)
            between()
            if stop.is_set():
                raise Interrupted(f"stopped during the {phase}; it starts over when the job resumes")
        return tick

    try:
        device = resolve_device(cfg.daemon.trainer_device, 0, "daemon.trainer_device")  # none there: the job fails
        cap_device_memory(device, cfg.daemon.trainer_device_memory_mb, DEVICE_MEMORY_KEY)  # gate and trial too
        if job.phase in (None, *STEP_PHASES):
            labelled = views.select(store, label_set=f"pack-{job.pack_id}", require_label_set=True)
            relabelled = {i.path for i in labelled}  # pinned for the pack too, but labelled by its label set
            train = [i for i in views.select(store, pinned="pack", pin_ref=job.pack_id) if i.path not in relabelled]
            replay = views.select(store, pinned="replay", label_set="pseudo")
            t = manifest.get("training", {})
            folder = pack_dir(store, job.pack_id) / "masks"
            masks = masks_directory(folder) if folder.is_dir() else {}
            spec = StepSpec(model=registry.model_path(active.version), new=[i.path for i in train + labelled],
                            new_classes=new_classes, replay=[i.path for i in replay],
                            replay_labels=views.label_source(store, replay), workdir=work / "step",
                            segmenter=None if masks else newest_segmenter(store), masks=masks or None,
                            replay_size=cfg.daemon.replay_size, theta=cfg.daemon.pseudo_label_theta,
                            calibrate_theta=cfg.daemon.calibrate_theta, epochs_stage1=t.get("epochs_stage1"),
                            epochs_stage2=t.get("epochs_stage2"), lr_scale=0.5 * t.get("lr_scale", 1.0),
                            memory_budget_mb=cfg.daemon.memory_budget_mb,
                            new_labels=views.label_source(store, labelled) if labelled else None,
                            adaptive_threads=adaptive, device=device,
                            device_memory_mb=cfg.daemon.trainer_device_memory_mb,
                            device_memory_setting=DEVICE_MEMORY_KEY)
            result = run_step(spec, progress=progress, stop=stop)
            for ls in result.label_sets:
                seq = store.get(ls.sequence_id)
                if not any(r.producer.get("job") == job.id for r in store.label_sets(seq.id, "pseudo")):
                    store.write_label_set(LabelSet(ls.sequence_id, "pseudo", ls.classes,
                                                   {**ls.producer, "job": job.id}, ls.keyframes))
            slot = registry.stage(result.checkpoint, source={"job": job.id, "pack": job.pack_id}, parent=active.version)
            step_summary = {"filter": result.filter_stats, "phase_seconds": result.phase_seconds,
                            "peak_rss_mb": result.peak_rss_mb, "memory_plan": result.memory, "device": str(device),
                            **({"device_peak_mb": result.device_peak_mb} if result.device_peak_mb is not None else {}),
                            "buffer": [b.to_json() for b in result.buffer]}
            job = jobs.update(job.id, phase="gate", progress=0.0, model=slot.version,
                              result={"step": step_summary})
        version = job.model
        assert version is not None
        summary = dict(job.result or {})

        def validation() -> list[Path]:
            return [i.path for i in views.select(store, pinned="validation")]

        def recent() -> list[Path]:
            n = cfg.daemon.trial_sequences
            return [i.path for i in views.select(store, source="drive")[-n:]] or \
                   [i.path for i in views.select(store, source="sim")[-n:]]

        checks = (("gate", validation, gate, "trial"), ("trial", recent, trial, "commit"))
        for phase, inputs, check, then in checks:  # each on the active model beside the new one
            if job.phase != phase:
                continue
            with phase_threads(adaptive, phase) as between:
                res = check(registry.model_path(active.version), registry.model_path(version), inputs(), cfg.daemon,
                            checked(phase, between), device)
            summary[phase] = res.to_dict()
            if not res.passed:
                why = f"{phase}: " + "; ".join(res.reasons)
                registry.rollback(why, version)
                return _fail(cfg, jobs, job, why, summary, version)
            registry.mark(version, "TRIAL", scores={phase: summary[phase]})
            job = jobs.update(job.id, phase=then, result=summary)
        if job.phase == "commit":
            registry.commit(version)
            _pin_buffer(store, summary["step"]["buffer"], version)
            jobs.finish(job.id, "done", summary, model=version)
            report(cfg.packs.outbox.expanduser(), job.pack_id, {"pack": job.pack_id, "state": "committed",
                                                                 "model": version, **summary}, cfg.record.vehicle)
            log.info("event=step_committed job=%d model=%s", job.id, version)
        return EXIT_OK
    except Interrupted:
        jobs.update(job.id, state="preempted", pid=None)
        log.info("event=step_preempted job=%d phase=%s", job.id, jobs.get(job.id).phase)
        return EXIT_INTERRUPTED
    except EdgeOmenError as e:
        return _fail(cfg, jobs, jobs.get(job.id), str(e))
    except torch.OutOfMemoryError as e:  # outside training's keyframes (which halve their micro-batch): gate, trial
        job = jobs.get(job.id)
        return _fail(cfg, jobs, job, str(out_of_memory(e, f"the job's {job.phase or 'start'}")))
    finally:
        store.close()


def _pin_buffer(store: Store, buffer: list[dict[str, Any]], version: str) -> None:
    """The new buffer pinned under the model that chose it; sequences that left it are unpinned."""
    try:
        for entry in buffer:
            store.pin(entry["sequence_id"], "replay", version, mirrored=False)
        for pin in store.catalog.pins(reason="replay"):
            if pin.ref != version:
                store.unpin(pin.sequence_id, "replay", pin.ref, mirrored=False)
    finally:
        store.write_mirror()


def _fail(cfg: Config, jobs: Jobs, job: Job, reason: str, summary: dict[str, Any] | None = None,
          version: str | None = None) -> int:
    body = {**(summary or {}), "reason": reason}
    jobs.finish(job.id, "failed", body, model=version)
    report(cfg.packs.outbox.expanduser(), job.pack_id, {"pack": job.pack_id, "state": "failed", **body},
           cfg.record.vehicle)
    log.error("event=step_failed job=%d reason=%s", job.id, reason)
    return EXIT_FAILED


class _Progress:
    """Phase and progress into the job row, at most every few seconds (SQLite writes are not free)."""

    def __init__(self, jobs: Jobs, job_id: int) -> None:
        self.jobs, self.job_id = jobs, job_id
        self.last: tuple[str, float] = ("", -1.0)
        self.last_ns = 0

    def __call__(self, phase: str, fraction: float) -> None:
        now = self.jobs.clock()
        if phase != self.last[0] or now - self.last_ns > 2e9 or fraction >= 1.0:
            self.jobs.update(self.job_id, phase=phase, progress=float(fraction))
            self.last, self.last_ns = (phase, fraction), now


REQUEST_FILE = "request"  # in <state_dir>/jobs: the daemon asks edge-omen-trainer.path for a trainer
STOP_FILE = "stop"  # ... and asks a running trainer to checkpoint and stop
STOP_POLL_S = 1.0


def control_dir(cfg: Config) -> Path:
    return cfg.paths.state_dir.expanduser() / "jobs"


def _watch_stop_file(path: Path, stop: threading.Event) -> None:
    """SIGTERM may not cross the units' boundaries: the daemon's stop file always does."""
    while not stop.wait(STOP_POLL_S):
        if path.exists():
            stop.set()


def main(cfg: Config, job_id: int | None) -> int:
    """`edge-omen trainer`: run the given job, or the running or next runnable one."""
    ctl = control_dir(cfg)
    store = Store.from_config(cfg)
    jobs = jobs_for(cfg, store)
    job = jobs.get(job_id) if job_id is not None else (jobs.running() or jobs.next_runnable())
    if job is not None and job.state != "running":
        jobs.start(job.id, os.getpid())  # before the request goes, so the daemon never sees neither
    store.close()
    durable.durable_unlink(ctl / REQUEST_FILE)  # taken: the .path unit must not start another
    if job is None:
        log.info("event=trainer_idle reason=no runnable job")
        return EXIT_OK
    durable.durable_unlink(ctl / STOP_FILE)
    from ..train.threads import use_threads  # imports torch: not for a trainer that has nothing to do

    use_threads(cfg.daemon.trainer_threads)  # 0: every core, then the step follows the free ones
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    threading.Thread(target=_watch_stop_file, args=(ctl / STOP_FILE, stop), daemon=True).start()
    try:
        return run_job(cfg, job.id, stop)
    finally:
        stop.set()
        signal.signal(signal.SIGTERM, previous)
