"""Jobs: one incremental step per accepted class or labels pack, kept in the catalog so a restart
continues where it stopped. The daemon creates and schedules them; the trainer process runs them and
reports its phase and progress here.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import BadInput, InputMissing
from ..packs import files as pack_files
from ..store.catalog import FINISHED_JOB_STATES
from ..store.store import Store

log = logging.getLogger("edge_omen.daemon")
RUNNABLE = ("queued", "preempted")
FINISHED = FINISHED_JOB_STATES


@dataclass(frozen=True)
class Job:
    id: int
    pack_id: str
    state: str
    phase: str | None
    progress: float
    attempts: int
    pid: int | None
    workdir: str
    model: str | None
    created_ns: int
    updated_ns: int
    result: dict[str, Any] | None
    crashes: int = 0  # trainer deaths in a row (OOM kill, a bug): the job fails at daemon.max_trainer_crashes

    @classmethod
    def from_row(cls, r: Any) -> Job:
        d = dict(r)
        d["result"] = json.loads(d["result"]) if d["result"] else None
        return cls(**d)


class Jobs:
    def __init__(self, store: Store, root: Path, clock: Callable[[], int] = time.time_ns) -> None:
        self.store = store
        self.cat = store.catalog
        self.root = root  # job work directories live under it
        self.clock = clock

    def create(self, pack_id: str) -> Job:
        now = self.clock()
        with self.cat.transaction() as db:
            cur = db.execute("INSERT INTO jobs (pack_id, state, workdir, created_ns, updated_ns) "
                             "VALUES (?, 'queued', '', ?, ?)", (pack_id, now, now))
            job_id = int(cur.lastrowid)
            workdir = self.root / f"job-{job_id}"
            db.execute("UPDATE jobs SET workdir = ? WHERE id = ?", (str(workdir), job_id))
            db.execute("UPDATE packs SET state = 'running' WHERE pack_id = ?", (pack_id,))
        self.store.write_mirror()
        if workdir.exists():  # a job of a catalog since rebuilt had this id: its checkpoints are not this job's
            log.warning("event=stale_job_workdir_removed path=%s", workdir)
            shutil.rmtree(workdir)
        return self.get(job_id)

    def get(self, job_id: int) -> Job:
        r = self.cat.db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone() if job_id < 2**63 else None
        if r is None:
            raise InputMissing(job_id, "job", "`edge-omen jobs ls` lists them")
        return Job.from_row(r)

    def all(self) -> list[Job]:
        return [Job.from_row(r) for r in self.cat.db.execute("SELECT * FROM jobs ORDER BY id")]

    def next_runnable(self) -> Job | None:
        r = self.cat.db.execute("SELECT * FROM jobs WHERE state IN ('queued', 'preempted') ORDER BY id LIMIT 1"
                                ).fetchone()
        return None if r is None else Job.from_row(r)

    def running(self) -> Job | None:
        r = self.cat.db.execute("SELECT * FROM jobs WHERE state = 'running' ORDER BY id LIMIT 1").fetchone()
        return None if r is None else Job.from_row(r)

    def update(self, job_id: int, **fields: Any) -> Job:
        if "result" in fields and fields["result"] is not None:
            fields["result"] = json.dumps(fields["result"], default=str)
        fields["updated_ns"] = self.clock()
        sets = ", ".join(f"{k} = ?" for k in fields)
        with self.cat.transaction() as db:
            db.execute(f"UPDATE jobs SET {sets} WHERE id = ?", [*fields.values(), job_id])
        return self.get(job_id)

    def start(self, job_id: int, pid: int) -> Job:
        job = self.get(job_id)
        if job.state not in RUNNABLE:
            raise BadInput(f"job {job_id} is {job.state}, not runnable")
        return self.update(job_id, state="running", pid=pid, attempts=job.attempts + 1)

    def finish(self, job_id: int, state: str, result: dict[str, Any], model: str | None = None) -> Job:
        """Close a job and its pack: done, failed or cancelled. What only the step needed goes with it, so
        a vehicle that takes a class pack a month does not keep every month's step: the pack's 'pack' pins
        (its sequences become ordinary data for retention; those the new buffer chose are pinned 'replay'),
        the pack's files but the newest segmenter (packs/files.py), and the job's work directory (a failed
        job's is kept until the next job fails, for an engineer to look at)."""
        assert state in FINISHED
        fields = {"state": state, "pid": None, "result": json.dumps(result, default=str), "model": model,
                  "updated_ns": self.clock()}
        with self.cat.transaction() as db:
            db.execute(f"UPDATE jobs SET {', '.join(f'{k} = ?' for k in fields)} WHERE id = ?",
                       [*fields.values(), job_id])
            job = self.get(job_id)
            db.execute("UPDATE packs SET state = ?, result = ? WHERE pack_id = ?",
                       ("done" if state == "done" else "failed", fields["result"], job.pack_id))
            released = self.store.release_pins("pack", job.pack_id)
        self.store.write_mirror()
        if pack_files.tidy(self.store):
            self.store.settle_pin_alarm()
        finished = [j for j in self.all() if j.state in FINISHED]
        kept = max((j.id for j in finished if j.state == "failed"), default=None)
        for old in finished:
            if old.id != kept and old.workdir and Path(old.workdir).exists():
                shutil.rmtree(old.workdir, ignore_errors=True)
        log.info("event=job_finished job=%d state=%s pack_pins_released=%d", job.id, state, released)
        return job

    def cancel(self, job_id: int, reason: str) -> Job:
        job = self.get(job_id)
        if job.state in FINISHED:
            raise BadInput(f"job {job_id} is already {job.state}")
        return self.finish(job_id, "cancelled", {"reason": reason})
