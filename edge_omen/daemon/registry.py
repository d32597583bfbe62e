"""The model registry: versioned model slots, STAGED -> TRIAL -> COMMITTED, or rejected / rolled back.

Layout under the registry root:
    v0001/model.pt, v0001/meta.json    one slot per version (meta.json: state, history, scores, reason)
    active -> v0001                    the model in use (a symlink, switched by an atomic rename)
    active.json                        what the driving stack reads: version, path, classes, sha256

A version is staged by building its directory under a temporary name and renaming it, so it appears
whole or not at all; the active pointer is replaced by renaming a new symlink over it, then
active.json is rewritten atomically. A crash at any moment leaves `active` pointing at a complete,
loadable model; `reconcile()` at start-up repairs active.json and drops half-staged directories.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from .. import durable
from ..errors import BadInput, InputMissing, VerificationError
from ..store.store import file_sha256

log = logging.getLogger("edge_omen.registry")

State = Literal["STAGED", "TRIAL", "COMMITTED", "SUPERSEDED", "REJECTED", "ROLLED_BACK"]
MODEL_FILE = "model.pt"
META_FILE = "meta.json"
ACTIVE = "active"
ACTIVE_JSON = "active.json"


@dataclass(frozen=True)
class Slot:
    version: str
    state: State
    classes: tuple[str, ...]
    source: dict[str, Any]  # where it came from: {"pack": ...} or {"job": ..., "pack": ...}
    parent: str | None  # the version it was trained from
    created_ns: int
    sha256: str
    scores: dict[str, Any] = field(default_factory=dict)  # gate and trial results
    reason: str | None = None  # why it was rejected or rolled back
    history: tuple[tuple[str, int], ...] = ()  # (state, time) oldest first


class Registry:
    def __init__(self, root: str | os.PathLike[str], clock: Callable[[], int] = time.time_ns,
                 notify_command: str = "") -> None:
        self.root = durable.make_dirs(root)
        self.clock = clock
        self.notify_command = notify_command  # run after a switch, e.g. to tell the driving stack

    # --- reading ---------------------------------------------------------------------------------

    def slots(self, readable_only: bool = False) -> list[Slot]:
        """Every version, oldest first. readable_only: skip (and log) a version whose meta.json is damaged,
        where one bad slot must not stop a rollback to another."""
        out = []
        for p in sorted(self.root.glob("v[0-9]*")):
            if not (p / META_FILE).exists() or p.name.endswith(durable.TEMP_SUFFIX):
                continue
            try:
                out.append(self.slot(p.name))
            except BadInput as e:
                if not readable_only:
                    raise
                log.error("event=model_slot_unreadable version=%s error=%s", p.name, e)
        return out

    def slot(self, version: str) -> Slot:
        path = self.root / version / META_FILE
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputMissing(version, "model version", "`edge-omen model ls` lists them") from None
        except ValueError as e:
            raise BadInput(f"{path} is not valid JSON: {e}", _REPAIR) from None
        except OSError as e:
            raise BadInput(f"{path} cannot be read: {e.strerror}", _REPAIR) from None
        return _from_json(d, path)

    def problem(self, version: str) -> str | None:
        """Why `version`'s model must not be made active (its file missing, or not the bytes it was staged
        with), or None. The driving stack loads whatever `active` points at: nothing unchecked goes there."""
        path = self.model_path(version)
        if not path.is_file():
            return f"{path} is missing"
        expected, actual = self.slot(version).sha256, file_sha256(path)
        if actual != expected:
            return f"{path} is not the file staged as {version} (SHA-256 {actual[:12]}…, staged {expected[:12]}…)"
        return None

    def model_path(self, version: str) -> Path:
        return self.root / version / MODEL_FILE

    def active_version(self) -> str | None:
        link = self.root / ACTIVE
        if not link.is_symlink():
            return None
        return os.readlink(link).rstrip("/").split("/")[-1]

    def active(self) -> Slot | None:
        v = self.active_version()
        if v is not None and self._dangling(v):
            raise BadInput(f"the active pointer {self.root / ACTIVE} names {v}, which is not in the registry",
                           "start the daemon (its start-up goes back to the last good version), or "
                           "`edge-omen model promote VERSION` one that `model ls` lists")
        return None if v is None else self.slot(v)

    def _dangling(self, version: str) -> bool:
        return not (self.root / version / META_FILE).exists()

    # --- changing --------------------------------------------------------------------------------

    def stage(self, checkpoint: str | os.PathLike[str], *, source: dict[str, Any], parent: str | None = None) -> Slot:
        """Copy a checkpoint into a new version slot (whole or not at all) in state STAGED."""
        from ..model.checkpoint import read_meta

        checkpoint = Path(checkpoint)
        meta = read_meta(checkpoint)  # refuses anything that does not load safely
        numbers = [int(p.name[1:]) for p in self.root.glob("v[0-9]*") if p.name[1:].isdigit()]
        version = f"v{max(numbers, default=0) + 1:04d}"
        tmp = self.root / f".{version}{durable.TEMP_SUFFIX}"
        shutil.rmtree(tmp, ignore_errors=True)
        durable.make_dirs(tmp)
        with open(checkpoint, "rb") as src, durable.create_file(tmp / MODEL_FILE) as out:
            shutil.copyfileobj(src, out, 1 << 20)
            durable.fsync_file(out)
        now = self.clock()
        slot = Slot(version=version, state="STAGED", classes=tuple(meta.classes), source=source, parent=parent,
                    created_ns=now, sha256=file_sha256(tmp / MODEL_FILE), history=(("STAGED", now),))
        durable.atomic_write_json(tmp / META_FILE, _to_json(slot))
        durable.durable_replace(tmp, self.root / version)
        log.info("event=model_staged version=%s classes=%s", version, ",".join(slot.classes))
        return slot

    def mark(self, version: str, state: State, *, scores: dict[str, Any] | None = None,
             reason: str | None = None) -> Slot:
        old = self.slot(version)
        slot = Slot(**{**old.__dict__, "state": state, "scores": {**old.scores, **(scores or {})},
                       "reason": reason if reason is not None else old.reason,
                       "history": old.history + ((state, self.clock()),)})
        durable.atomic_write_json(self.root / version / META_FILE, _to_json(slot))
        log.info("event=model_%s version=%s%s", state.lower(), version, f" reason={reason!r}" if reason else "")
        return slot

    def commit(self, version: str) -> Slot:
        """Make `version` the active model: switch the pointer, then the version file, then tell the stack."""
        slot, previous = self.slot(version), self.active_version()
        if previous == version and slot.state == "COMMITTED":
            raise BadInput(f"model {version} is already the active one")
        # COMMITTED but not active: the pointer was moved by hand, and this puts it back
        if slot.state not in ("TRIAL", "STAGED", "SUPERSEDED", "ROLLED_BACK", "COMMITTED"):
            raise BadInput(f"model {version} is {slot.state} and cannot be made active")
        self._switch(version)
        if previous and previous != version and not self._dangling(previous):  # a promote repairs a dangling one
            self.mark(previous, "SUPERSEDED")
        return self.mark(version, "COMMITTED")

    def rollback(self, reason: str, version: str | None = None) -> Slot | None:
        """Turn the active model (or `version`) back to the one it replaced. Returns the new active."""
        target = version or self.active_version()
        if target is None:
            raise BadInput("there is no active model to roll back")
        if version is None:
            self.active()  # a dangling pointer is named as one
        slot = self.slot(target)
        if self.active_version() == target:
            back = self._previous_good(target)
            if back is None:
                raise BadInput(f"model {target} has no earlier committed model to roll back to")
            self._switch(back)
            self.mark(back, "COMMITTED")
        self.mark(target, "ROLLED_BACK" if slot.state in ("COMMITTED", "TRIAL", "SUPERSEDED") else "REJECTED",
                  reason=reason)
        return self.active()

    def _previous_good(self, version: str) -> str | None:
        """The newest older version that was in use once (its parent first)."""
        slot = self.slot(version)
        candidates = [slot.parent] if slot.parent else []
        candidates += [s.version for s in reversed(self.slots(readable_only=True)) if s.version < version
                       and any(h[0] == "COMMITTED" for h in s.history)]
        for v in candidates:
            try:
                if v and self.problem(v) is None:
                    return v
            except BadInput:  # the parent's own meta.json is damaged
                continue
        return None

    def _switch(self, version: str) -> None:
        slot = self.slot(version)
        why = self.problem(version)
        if why:
            raise VerificationError(f"model {version} cannot be made active: {why}",
                                    "stage it again from its checkpoint, or make another version active")
        durable.durable_symlink(version, self.root / ACTIVE)
        durable.atomic_write_json(self.root / ACTIVE_JSON, {
            "version": version, "path": str(self.model_path(version)), "classes": list(slot.classes),
            "sha256": slot.sha256, "switched_ns": self.clock()})
        log.info("event=model_switched version=%s", version)
        if self.notify_command:
            try:
                subprocess.run([*self.notify_command.split(), version, str(self.model_path(version))],
                               timeout=30, check=False)
            except (OSError, subprocess.TimeoutExpired) as e:
                log.error("event=model_notify_failed command=%r error=%s", self.notify_command, e)

    def prune(self, keep: int, in_use: Collection[str] = ()) -> list[str]:
        """Remove versions no one will go back to, so a vehicle that takes a pack a month does not keep
        every model it ever had. Kept: the active one, the `keep` newest others that were in use once
        (what a rollback goes to), the newest rejected or rolled back one (for an engineer to look at),
        the newest of all (version numbers are never reused), and `in_use` (a job's staged model). A
        STAGED or TRIAL version no job holds is a crashed trainer's leftover and goes. Returns those removed."""
        slots = self.slots(readable_only=True)
        active = self.active_version()
        used = [s.version for s in slots if s.version != active and any(h[0] == "COMMITTED" for h in s.history)]
        refused = [s.version for s in slots if s.state in ("REJECTED", "ROLLED_BACK")]
        kept = {active, *(used[-keep:] if keep else []), *refused[-1:], *in_use}
        if slots:
            kept.add(slots[-1].version)
        removed = []
        for s in slots:
            if s.version in kept:
                continue
            doomed = self.root / f".{s.version}{durable.TEMP_SUFFIX}"  # reconcile() finishes a cut removal
            durable.durable_replace(self.root / s.version, doomed)
            shutil.rmtree(doomed)
            removed.append(s.version)
        if removed:
            log.info("event=models_pruned removed=%s kept=%s", ",".join(removed), ",".join(sorted(k for k in kept if k)))
        return removed

    # --- start-up ----------------------------------------------------------------------------------

    def reconcile(self) -> list[str]:
        """Repair what a crash can leave: half-staged slots, a version file behind the pointer."""
        notes = []
        for tmp in self.root.glob(f".v*{durable.TEMP_SUFFIX}"):
            shutil.rmtree(tmp, ignore_errors=True)
            notes.append(f"removed half-staged {tmp.name}")
        v = self.active_version()
        why = None if v is None else self.problem(v)
        if v is not None and why:
            back = self._previous_good(v)
            notes.append(f"active {v}: {why}; back to {back}")
            if back is None:
                (self.root / ACTIVE).unlink()
                v = None
            else:
                self._switch(back)
                v = back
        if v is not None:
            try:
                current = json.loads((self.root / ACTIVE_JSON).read_text()).get("version")
            except (FileNotFoundError, ValueError):
                current = None
            if current != v:
                self._switch(v)
                notes.append(f"active.json said {current}, the pointer {v}: rewrote it")
            if self.slot(v).state != "COMMITTED":
                self.mark(v, "COMMITTED")
        return notes


_REPAIR = "restore the version's directory from a backup, or remove it (`edge-omen model ls` shows the rest)"
_FIELDS: dict[str, Any] = {"version": str, "state": str, "classes": list, "source": dict, "created_ns": int,
                           "sha256": str, "parent": (str, type(None)), "scores": dict, "reason": (str, type(None)),
                           "history": list}
_OPTIONAL = ("scores", "reason", "history")


def _from_json(d: Any, path: Path) -> Slot:
    """A slot from its meta.json, each field checked (unknown fields, from a newer edge-omen, are ignored)."""
    if not isinstance(d, dict):
        raise BadInput(f"{path} is malformed: a JSON object is needed, not {type(d).__name__}", _REPAIR)
    for name, kind in _FIELDS.items():
        if name not in d and name not in _OPTIONAL:
            raise BadInput(f"{path} is malformed: field {name!r} is missing", _REPAIR)
        if name in d and (not isinstance(d[name], kind) or isinstance(d[name], bool)):
            raise BadInput(f"{path} is malformed: field {name!r} is {d[name]!r}", _REPAIR)
    if d["state"] not in get_args(State):
        raise BadInput(f"{path} is malformed: state {d['state']!r} is none of {', '.join(get_args(State))}", _REPAIR)
    if not all(isinstance(c, str) for c in d["classes"]) or not all(
            isinstance(h, list) and len(h) == 2 and isinstance(h[0], str) and isinstance(h[1], int)
            for h in d.get("history", [])):
        raise BadInput(f"{path} is malformed: its classes or history are not what edge-omen writes", _REPAIR)
    fields = {k: d[k] for k in _FIELDS if k in d}
    return Slot(**{**fields, "classes": tuple(d["classes"]), "history": tuple(tuple(h) for h in d.get("history", []))})


def _to_json(slot: Slot) -> dict[str, Any]:
    d = dict(slot.__dict__)
    d["classes"] = list(slot.classes)
    d["history"] = [list(h) for h in slot.history]
    return d


