"""The vehicle service: records drives, takes in packs, runs steps while parked, reports what it does.

What runs, and when (the table a newcomer reads first):

| part                 | where                        | when                                           |
|----------------------|------------------------------|------------------------------------------------|
| recorder + sources   | threads (edge_omen/record)   | always                                         |
| control socket       | a thread (control.py)        | always                                         |
| main loop (`tick`)   | the main thread              | every `daemon.tick_s`: watchdog, inbox, queue, |
|                      |                              | trainer, status, metrics                       |
| trainer              | a child process (trainer.py) | when a job is queued and the vehicle is parked |
|                      | or edge-omen-trainer.service | for `hold_s`; SIGTERM as soon as it is not     |

Start-up repairs before anything runs: the store is reconciled (torn recordings recovered; a damaged
catalog moved to quarantine and rebuilt from the files and its mirror, so recording never waits on a
person), pack
ingests a crash interrupted are rolled back, the registry's active pointer is checked, and a job whose
trainer died is marked preempted. Then READY=1.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .. import durable
from ..config import Config, load_config
from ..errors import EXIT_INTERRUPTED, EXIT_OK, EdgeOmenError
from ..packs import files as pack_files
from ..packs.ingest import process, recover_interrupted
from ..packs.keys import TrustStore
from ..packs.manifest import PackRejected
from ..packs.quarantine import Quarantine
from ..packs.verify import Limits
from ..record.recorder import POSE_HINTS
from ..record.run import Session, open_session, run_session
from ..store.store import Store
from . import prometheus
from .control import ControlServer
from .footprint import footprint
from .jobs import FINISHED, Job, Jobs
from .notify import Notifier
from .outbox import report, report_rejection
from .parked import ParkedRule, Verdict
from .registry import Registry
from .trainer import EXIT_FAILED, REQUEST_FILE, STOP_FILE, control_dir, jobs_for, registry_for

log = logging.getLogger("edge_omen.daemon")

METRICS_EVERY_S = 10.0


@dataclasses.dataclass
class Trainer:
    job_id: int
    proc: subprocess.Popen[bytes] | None  # None: the systemd unit runs it (pid from the job row)
    started: float
    preempt_deadline: float | None = None


def lower_priority(nice: int) -> None:
    """Run in the trainer child (after setsid, before exec). A new session gets its own scheduler
    autogroup on Linux, and niceness only ranks tasks inside their group: without the group's own nice
    the trainer would take an equal share of the CPUs from the recorder whatever its `trainer_nice`."""
    os.nice(nice)
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(f"{nice}\n")
    except OSError:
        pass  # no autogroups (kernel without them, or not Linux): the niceness alone is what counts


class Daemon:
    def __init__(self, cfg: Config, config_path: str | None = None, overrides: list[str] | None = None,
                 notifier: Notifier | None = None, clock: Callable[[], int] = time.time_ns,
                 trainer_command: list[str] | None = None) -> None:
        self.cfg = cfg
        self.config_path, self.overrides = config_path, overrides or []
        self.notifier = notifier or Notifier()
        self.clock = clock
        self.trainer_command = trainer_command  # default: this interpreter running `edge-omen trainer`
        self.state_dir = durable.make_dirs(cfg.paths.state_dir.expanduser())
        self.stop_event = threading.Event()
        self.reload_event = threading.Event()
        self.trainer: Trainer | None = None
        self.last_rejection: dict[str, Any] | None = None
        self.events: list[str] = []  # the last few named events, for status
        self.tick_error: str | None = None  # the loop's current fault, until a tick succeeds again
        self._last_watchdog = 0.0
        self._last_metrics = 0.0
        self._skipped_seen = (0, 0)  # the recorder's (no pose, camera missing) counts at the last tick
        self._skipping = False
        self._keyframes_seen = 0
        self._paused_seen: str | None = None  # why the recorder was paused at the last tick

    # --- start and stop ----------------------------------------------------------------------------

    def start(self) -> None:
        cfg = self.cfg
        self.store = Store.from_config(cfg, rebuild_damaged_catalog=True)  # the vehicle keeps recording
        self.session: Session = open_session(cfg, self.store)  # reconciles the store first
        rolled = recover_interrupted(self.store)
        self.registry: Registry = registry_for(cfg)
        notes = self.registry.reconcile()
        self.jobs: Jobs = jobs_for(cfg, self.store)
        for job in self.jobs.all():
            if job.state == "running" and not _alive(job.pid):
                self.jobs.update(job.id, state="preempted", pid=None)
                notes.append(f"job {job.id}'s trainer was gone: preempted")
        for n in notes + [f"rolled back the interrupted ingest of {p}" for p in rolled]:
            self._event(f"startup {n}")
        self.rule = ParkedRule(cfg.daemon)
        self.trust_dir = cfg.packs.trust_dir.expanduser()
        self.control = ControlServer(self.state_dir / "control.sock", self._handlers(), cfg.daemon.socket_group)
        self.control.start()
        self.recorder_stop = threading.Event()
        self.recorder_thread = threading.Thread(target=run_session, args=(self.session, self.recorder_stop),
                                                name="recorder", daemon=True)
        self.recorder_thread.start()
        self.notifier.ready(self.status_line())
        self._event("ready")

    def shutdown(self) -> None:
        self.notifier.stopping("stopping: finishing the open sequence" +
                               (" and checkpointing the step" if self.trainer else ""))
        if self.trainer is not None:
            self._preempt("the service is stopping")
            self._wait_trainer(self.cfg.daemon.preempt_timeout_s)
        self.recorder_stop.set()
        self.recorder_thread.join(timeout=30)
        self.control.stop()
        self.store.close()
        self._event("stopped")

    def run(self) -> int:
        """The main loop, until SIGTERM/SIGINT. SIGHUP reloads the configuration."""
        handlers = {signal.SIGTERM: self.handle_exit, signal.SIGINT: self.handle_exit, signal.SIGHUP: self.handle_reload}
        previous = {s: signal.signal(s, h) for s, h in handlers.items()}
        try:
            self.start()
            while not self.stop_event.is_set():
                self.guarded_tick()
                self.stop_event.wait(self._next_wait())
            self.shutdown()
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
        return EXIT_OK

    def guarded_tick(self) -> None:
        """The loop boundary: an expected error is logged and shown in status, and the daemon keeps serving.
        A fault that persists (a missing trust store, a full disk) is logged once, not every tick."""
        try:
            self.tick()
        except (EdgeOmenError, OSError) as e:  # OSError: a folder it may not list, an outbox it cannot write
            text = str(e) if isinstance(e, EdgeOmenError) else f"{e.strerror or e} ({e.filename})"
            if text != self.tick_error:
                self._event(f"tick_failed error={text}", logging.ERROR)
            self.tick_error = text
            return
        if self.tick_error is not None:
            self._event("tick_recovered")
        self.tick_error = None

    def handle_exit(self, sig: int, frame: object) -> None:
        self.stop_event.set()

    def handle_reload(self, sig: int, frame: object) -> None:
        self.reload_event.set()

    def _next_wait(self) -> float:
        wd = self.notifier.watchdog_interval_s
        return min(self.cfg.daemon.tick_s, wd) if wd else self.cfg.daemon.tick_s

    # --- one turn of the loop -----------------------------------------------------------------------

    def tick(self) -> None:
        now = time.monotonic()
        if self.notifier.watchdog_interval_s and now - self._last_watchdog >= self.notifier.watchdog_interval_s * 0.9:
            self.notifier.watchdog()
            self._last_watchdog = now
        if self.reload_event.is_set():
            self.reload_event.clear()
            self._reload()
        self._watch_recording()
        self._take_inbox()
        self._schedule_packs()
        verdict = self.rule.evaluate(self.session.vehicle_state, self.clock())
        self._manage_trainer(verdict)
        self.notifier.status(self.status_line(verdict))
        if now - self._last_metrics >= METRICS_EVERY_S:
            self._write_metrics(verdict)
            self._last_metrics = now

    def _watch_recording(self) -> None:
        """Say once when the recorder starts skipping keyframes, and once when it writes them again: a
        drive recorded without a pose (a DBC whose signals do not match, a GNSS without a fix) holds no
        keyframe to train on, and only a counter showed it. And say when recording pauses in park, and
        when it resumes."""
        s = self.session.recorder.stats
        skipped = (s.keyframes_no_pose, s.keyframes_incomplete)
        if skipped != self._skipped_seen and not self._skipping:
            self._skipping = True
            pose = self.session.recorder.s.pose_source
            hint = f' hint="{POSE_HINTS[pose]}"' if skipped[0] and pose in POSE_HINTS else ""
            self._event(f"keyframes_skipped no_pose={skipped[0]} camera_missing={skipped[1]} pose_source={pose}"
                        + hint, logging.WARNING)
        elif skipped == self._skipped_seen and self._skipping and s.keyframes > self._keyframes_seen:
            self._skipping = False
            self._event(f"keyframes_written_again keyframes={s.keyframes}")
        self._skipped_seen, self._keyframes_seen = skipped, s.keyframes
        if s.paused != self._paused_seen:
            self._event(f"recording_paused why={s.paused!r}" if s.paused else "recording_resumed")
            self._paused_seen = s.paused

    def _take_inbox(self) -> None:
        inbox = self.cfg.packs.inbox.expanduser()
        if not inbox.is_dir():
            return
        files = sorted(p for p in inbox.iterdir() if p.is_file() and not p.name.startswith("."))
        if not files:
            return
        trust = TrustStore(self.trust_dir)
        p = self.cfg.packs
        quarantine, limits = Quarantine.from_config(p), Limits.from_config(p)
        for f in files:
            try:
                acc = process(f, self.store, trust, quarantine, limits=limits)
            except PackRejected as e:
                self.last_rejection = {"pack": f.name, "code": e.code, "reason": e.message}
                self._event(f"pack_rejected file={f.name} code={e.code}")
                report_rejection(p.outbox.expanduser(), f.name, {"pack": f.name, "state": "rejected",
                                                                 "code": e.code, "reason": e.message},
                                 self.cfg.record.vehicle, p.outbox_max_rejections)
                continue
            self._event(f"pack_accepted id={acc.pack_id} kind={acc.kind}")
            report(p.outbox.expanduser(), acc.pack_id, {"pack": acc.pack_id, "state": "accepted", "kind": acc.kind,
                                                         "version": acc.version, "classes": list(acc.classes)},
                   self.cfg.record.vehicle)

    def _schedule_packs(self) -> None:
        """Queued packs in order: a base pack provisions now; class and labels packs become jobs."""
        rows = self.store.catalog.db.execute(
            "SELECT pack_id, kind, manifest FROM packs WHERE state = 'queued' ORDER BY queued_ns").fetchall()
        for pack_id, kind, manifest in rows:
            if kind == "base":
                self._provision(pack_id, json.loads(manifest))
            else:
                self.jobs.create(pack_id)
                self._event(f"job_queued pack={pack_id}")

    def _provision(self, pack_id: str, manifest: dict[str, Any]) -> None:
        model = next(f for f in manifest["files"] if f["role"] == "model")
        slot = self.registry.stage(pack_files.pack_dir(self.store, pack_id) / Path(model["path"]).name,
                                   source={"pack": pack_id}, parent=self.registry.active_version())
        self.registry.commit(slot.version)  # a base pack's model is trusted by its signature
        with self.store.catalog.transaction() as db:
            db.execute("UPDATE packs SET state = 'done', result = ? WHERE pack_id = ?",
                       (json.dumps({"model": slot.version}), pack_id))
        self.store.write_mirror()
        pack_files.tidy(self.store)  # the model is in the registry now
        self._event(f"provisioned pack={pack_id} model={slot.version}")
        self._prune_models()
        report(self.cfg.packs.outbox.expanduser(), pack_id, {"pack": pack_id, "state": "committed",
                                                             "model": slot.version}, self.cfg.record.vehicle)

    def _manage_trainer(self, verdict: Verdict) -> None:
        t = self.trainer
        if t is not None:
            code = t.proc.poll() if t.proc is not None else self._unit_exit(t)
            if code is not None:
                self._trainer_exited(t, code)
            elif not verdict.parked and t.preempt_deadline is None:
                self._preempt("the vehicle is no longer parked: " + ", ".join(verdict.why_not))
            elif t.preempt_deadline is not None and time.monotonic() > t.preempt_deadline:
                self._kill_trainer("did not stop within daemon.preempt_timeout_s")
            return
        if verdict.ready:
            job = self.jobs.running() or self.jobs.next_runnable()
            if job is not None:
                self._launch(job.id)

    def _launch(self, job_id: int) -> None:
        if self.cfg.daemon.trainer_launch == "systemd":
            ctl = durable.make_dirs(control_dir(self.cfg))
            durable.durable_unlink(ctl / STOP_FILE)
            durable.atomic_write(ctl / REQUEST_FILE, f"{job_id}\n")  # edge-omen-trainer.path starts the unit
            self.trainer = Trainer(job_id, None, time.monotonic())
            self._event(f"trainer_requested job={job_id}")
            return
        cmd = self.trainer_command or [sys.executable, "-m", "edge_omen"]
        if self.config_path:
            cmd = [*cmd, "--config", self.config_path]
        for o in self.overrides:
            cmd = [*cmd, "--set", o]
        cmd = [*cmd, "trainer", "--job", str(job_id)]
        if shutil.which("ionice"):
            cmd = ["ionice", "-c", "3", *cmd]  # idle I/O: the recorder's writes come first
        nice = self.cfg.daemon.trainer_nice
        proc = subprocess.Popen(cmd, preexec_fn=lambda: lower_priority(nice), start_new_session=True)
        self.jobs.start(job_id, proc.pid)
        self.trainer = Trainer(job_id, proc, time.monotonic())
        self._event(f"trainer_started job={job_id} pid={proc.pid}")

    def _unit_exit(self, t: Trainer) -> int | None:
        """The trainer unit's outcome, read from its job row (None while it is starting or running)."""
        job = self.jobs.get(t.job_id)
        if (control_dir(self.cfg) / REQUEST_FILE).exists() or (job.state == "running" and _alive(job.pid)):
            return None  # not started yet, or still at it
        if job.state == "running":
            return -1  # it died without saying why
        return {"preempted": EXIT_INTERRUPTED, "failed": EXIT_FAILED}.get(job.state, EXIT_OK)

    def _preempt(self, why: str) -> None:
        t = self.trainer
        assert t is not None
        durable.atomic_write(durable.make_dirs(control_dir(self.cfg)) / STOP_FILE, f"{t.job_id}\n")
        pid = t.proc.pid if t.proc is not None else self.jobs.get(t.job_id).pid
        if pid:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        t.preempt_deadline = time.monotonic() + self.cfg.daemon.preempt_timeout_s
        self._event(f"trainer_preempted job={t.job_id} why={why}")

    def _kill_trainer(self, why: str) -> None:
        t = self.trainer
        assert t is not None
        if t.proc is not None:
            t.proc.kill()
            t.proc.wait()
        self.jobs.update(t.job_id, state="preempted", pid=None)
        self._event(f"trainer_killed job={t.job_id} why={why}")
        self.trainer = None

    def _wait_trainer(self, timeout_s: float) -> None:
        t = self.trainer
        if t is None or t.proc is None:
            return
        try:
            self._trainer_exited(t, t.proc.wait(timeout=timeout_s))
        except subprocess.TimeoutExpired:
            self._kill_trainer("did not stop at shutdown")

    def _trainer_exited(self, t: Trainer, code: int) -> None:
        self.trainer = None
        job = self.jobs.get(t.job_id)
        if code == EXIT_INTERRUPTED:
            self.jobs.update(job.id, crashes=0)
            self._event(f"trainer_stopped job={job.id} phase={job.phase} (resumable)")
        elif code == EXIT_OK:
            self._event(f"trainer_done job={job.id} state={job.state} model={job.model}")
        else:
            self._event(f"trainer_exited job={job.id} code={code}" + (" (failed)" if code == EXIT_FAILED else ""))
            if job.state == "running":  # it died (OOM kill, a bug) before recording why
                self._crashed(job, code)
        if code != EXIT_INTERRUPTED:
            self._prune_models()

    def _prune_models(self) -> None:
        """After a step or a provisioning: models no rollback will go to leave the disk."""
        in_use = {j.model for j in self.jobs.all() if j.state not in FINISHED and j.model}
        for v in self.registry.prune(self.cfg.daemon.keep_models, in_use):
            self._event(f"model_removed version={v}")

    def _crashed(self, job: Job, code: int) -> None:
        """Resumed later, unless it keeps dying: then it fails, rather than use every parked hour on it."""
        crashes, limit = job.crashes + 1, self.cfg.daemon.max_trainer_crashes
        if crashes < limit:
            self.jobs.update(job.id, state="preempted", pid=None, crashes=crashes)
            return
        why = "killed by a signal" if code < 0 else f"exit code {code}"
        reason = (f"the trainer died {crashes} times in a row without saying why (last: {why}, phase "
                  f"{job.phase}); its error is in the journal (journalctl -u edge-omen -u edge-omen-trainer)")
        body = {**(job.result or {}), "reason": reason}
        self.jobs.update(job.id, crashes=crashes)
        self.jobs.finish(job.id, "failed", body)
        report(self.cfg.packs.outbox.expanduser(), job.pack_id, {"pack": job.pack_id, "state": "failed", **body},
               self.cfg.record.vehicle)
        self._event(f"job_failed job={job.id} crashes={crashes}", logging.ERROR)

    def _reload(self) -> None:
        try:
            cfg = load_config(self.config_path, overrides=self.overrides)
        except EdgeOmenError as e:
            self._event(f"reload_refused error={e}")
            return
        self.cfg = dataclasses.replace(self.cfg, daemon=cfg.daemon, packs=cfg.packs, log=cfg.log)
        self.rule = ParkedRule(cfg.daemon)
        self._event("reloaded (recording settings apply after a restart)")

    # --- what the service says about itself ---------------------------------------------------------

    def status(self) -> dict[str, Any]:
        verdict = self.rule.evaluate(self.session.vehicle_state, self.clock())
        active = self.registry.active()
        rec = dataclasses.asdict(self.session.recorder.stats)
        rec.pop("finished", None)
        usage = self.store.usage()
        running = self.jobs.running()
        return {
            "recording": {"open_sequence": rec["open_sequence"], **rec},
            "vehicle": dataclasses.asdict(self.session.vehicle_state) if self.session.vehicle_state else None,
            "parked": {"parked": verdict.parked, "ready": verdict.ready, "why_not": list(verdict.why_not)},
            "store": dataclasses.asdict(usage),
            "disk": footprint(self.cfg),
            "buffer": {"size": len({p.sequence_id for p in self.store.catalog.pins(reason="replay")}),
                       "target": self.cfg.daemon.replay_size},
            "model": None if active is None else {"version": active.version, "classes": list(active.classes)},
            "job": None if running is None else {"id": running.id, "pack": running.pack_id, "phase": running.phase,
                                                 "progress": running.progress},
            "queue": [dataclasses.asdict(j) for j in self.jobs.all() if j.state in ("queued", "preempted")],
            "last_job": last_job(self.jobs),
            "last_rejection": self.last_rejection,
            "error": self.tick_error,
            "events": self.events[-20:],
        }

    def status_line(self, verdict: Verdict | None = None) -> str:
        rec = self.session.recorder.stats
        pins = {p.sequence_id for p in self.store.catalog.pins(reason="replay")}
        active = self.registry.active() if hasattr(self, "registry") else None
        running = self.jobs.running() if hasattr(self, "jobs") else None
        parts = ["recording paused (in park)" if rec.paused else f"recording {rec.open_sequence or 'idle'}",
                 f"buffer {len(pins)}/{self.cfg.daemon.replay_size}", f"model {active.version if active else 'none'}"]
        if running is not None:
            parts.append(f"step {running.pack_id} {running.phase or 'starting'} {running.progress:.0%}")
        elif verdict is not None and not verdict.ready and self.jobs.next_runnable() is not None:
            parts.append("step waiting: " + ", ".join(verdict.why_not))
        alarms = self.store.catalog.alarms()
        if alarms:
            parts.append("ALARM " + ",".join(alarms))
        return "; ".join(parts)

    def _write_metrics(self, verdict: Verdict) -> None:
        s = self.session.recorder.stats
        usage = self.store.usage()
        active = self.registry.active()
        running = self.jobs.running()
        gate = (active.scores.get("gate", {}) if active else {}) or {}
        m: dict[str, Any] = {
            "recorder_frames_total": ("camera frames received", s.frames_in),
            "recorder_frames_dropped_total": ("camera frames dropped (queue full)", s.frames_dropped),
            "recorder_can_frames_total": ("CAN frames received", s.can_in),
            "recorder_can_dropped_total": ("CAN frames dropped (queue full)", s.can_dropped),
            "recorder_keyframes_total": ("keyframes written", s.keyframes),
            "recorder_keyframes_skipped_total": ("keyframes not written, by why",
                                                 {(("why", "no_pose"),): s.keyframes_no_pose,
                                                  (("why", "camera_missing"),): s.keyframes_incomplete}),
            "recorder_disk_errors_total": ("write failures while recording", s.disk_errors),
            "recorder_paused": ("1 while recording is paused (the vehicle stands in park)", s.paused is not None),
            "store_bytes": ("bytes the store holds within its quota (sequences, label sets, pack files, "
                            "quarantine)", usage.held_bytes),
            "store_pinned_bytes": ("bytes held by pinned sequences and their label sets", usage.pinned_bytes),
            "store_quota_bytes": ("the store's byte quota", usage.quota_bytes),
            "store_free_bytes": ("free bytes on the store's filesystem", usage.free_bytes),
            "store_alarms": ("active store alarms", len(usage.alarms)),
            "buffer_sequences": ("sequences in the replay buffer",
                                 len({p.sequence_id for p in self.store.catalog.pins(reason="replay")})),
            "parked": ("1 when the parked rule holds", verdict.parked),
            "job_running": ("1 while a step runs", running is not None),
            "job_progress": ("progress of the running step's phase", running.progress if running else 0.0),
            "model_version": ("the active model's version number", int(active.version[1:]) if active else 0),
        }
        if gate.get("old"):
            m["gate_map_f"] = ("mAP_f of the active model on validation at its gate",
                               {(("class", c), ("when", "after")): v["after"] for c, v in gate["old"].items()})
        prometheus.write(self.cfg.daemon.metrics_file.expanduser(), m)

    def _event(self, text: str, level: int = logging.INFO) -> None:
        self.events.append(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {text}")
        del self.events[:-100]
        log.log(level, "event=%s", text)

    def _handlers(self) -> dict[str, Callable[[dict[str, Any]], Any]]:
        return {"status": lambda req: self.status()}


def last_job(jobs: Jobs) -> dict[str, Any] | None:
    """The most recent finished job: what happened to the last pack, and why."""
    done = [j for j in jobs.all() if j.state in ("done", "failed", "cancelled")]
    if not done:
        return None
    j = done[-1]
    return {"id": j.id, "pack": j.pack_id, "state": j.state, "model": j.model,
            "reason": (j.result or {}).get("reason")}


def _alive(pid: int | None) -> bool:
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
