"""What a catalog rebuilt from the files could not learn from them, kept beside it.

The sequence files describe themselves, so `store recover` can rebuild their rows after the catalog is
lost or damaged. Four things live only in the catalog: which sequences are pinned (the replay buffer,
pack data, validation sets: the store must never evict them), each pack issuer's last accepted version
(what refuses an old pack replayed), the accepted packs (the vehicle's classes, the queue, where a
step finds its manifest and segmenter) and the finished jobs (the vehicle's history of steps: what each
gate and trial decided, which model it made). ROOT/catalog-mirror.json holds a copy, rewritten
atomically after they change. A catalog made new beside a mirror takes the issuers, packs and finished
jobs back at once (a pack whose unfinished job the catalog lost is queued again, to run from the start;
job ids go on after the restored ones) and marks the pins pending; reconciliation puts them back once
the files are adopted, and only then is the mirror rewritten.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

from .. import durable
from ..errors import BadInput
from .catalog import FINISHED_JOB_STATES, PIN_REASONS, Catalog, Pin

log = logging.getLogger("edge_omen.store")
MIRROR_NAME = "catalog-mirror.json"
FORMAT = 1
_PENDING_KEY = "mirror_restore"
PACK_COLUMNS = ("pack_id", "issuer", "version", "kind", "state", "classes", "manifest", "file_sha256", "received_ns",
                "queued_ns", "result")
JOB_COLUMNS = ("id", "pack_id", "state", "phase", "progress", "attempts", "pid", "workdir", "model", "created_ns",
               "updated_ns", "result", "crashes")


@dataclass(frozen=True)
class Mirror:
    pins: tuple[Pin, ...]
    pinned_sha256: dict[str, str | None]  # sequence id -> its content hash when it was pinned
    issuers: dict[str, tuple[int, int]]  # issuer -> (last_version, last_trusted_ns)
    packs: tuple[tuple, ...]  # rows of the packs table, PACK_COLUMNS
    jobs: tuple[tuple, ...] = ()  # rows of the jobs table, JOB_COLUMNS, finished ones only


@dataclass(frozen=True)
class Restored:
    pins: int
    not_restored: tuple[str, ...]  # pinned sequences whose file is gone or holds other content


def snapshot(catalog: Catalog) -> dict:
    pins = catalog.pins()
    hashes = dict(catalog.db.execute("SELECT DISTINCT s.id, s.content_sha256 FROM pins p JOIN sequences s "
                                     "ON s.id = p.sequence_id ORDER BY s.id").fetchall())
    issuers = {r[0]: [r[1], r[2]] for r in catalog.db.execute("SELECT * FROM issuers ORDER BY issuer")}
    packs = [list(r) for r in catalog.db.execute(f"SELECT {', '.join(PACK_COLUMNS)} FROM packs WHERE state != "
                                                 "'ingesting' ORDER BY received_ns, pack_id")]
    jobs = [list(r) for r in catalog.db.execute(f"SELECT {', '.join(JOB_COLUMNS)} FROM jobs WHERE state IN "
                                                f"({', '.join('?' * len(FINISHED_JOB_STATES))}) ORDER BY id",
                                                FINISHED_JOB_STATES)]
    return {"format": FORMAT, "pins": [[p.sequence_id, p.reason, p.ref, p.created_ns] for p in pins],
            "pinned_sha256": hashes, "issuers": issuers, "packs": packs, "jobs": jobs}


def disagreement(catalog: Catalog) -> str | None:
    """How the mirror beside the catalog differs from it, or None (for `store verify`; reconciliation
    rewrites a stale one)."""
    path = catalog.path.parent / MIRROR_NAME
    want = snapshot(catalog)
    if not path.exists():
        if not any(want[k] for k in ("pins", "issuers", "packs")):
            return None  # nothing to mirror yet
        return "missing (`edge-omen store recover` writes it now; the next start-up or pin change would)"
    try:
        have = read(path)
    except BadInput as e:
        return f"{e} (`edge-omen store recover` moves it aside and writes it again)"
    diffs = [f"{what} {len(mine)} here, {len(theirs)} in the catalog"
             for what, mine, theirs in (("pins", have.pins, want["pins"]), ("issuers", have.issuers, want["issuers"]),
                                        ("packs", have.packs, want["packs"]), ("finished jobs", have.jobs, want["jobs"]))
             if len(mine) != len(theirs)]
    if not diffs and json.loads(path.read_text()) != json.loads(json.dumps(want)):
        diffs = ["same counts, other content"]
    return None if not diffs else "stale: " + "; ".join(diffs) + " (`edge-omen store recover` rewrites it now; the next start-up or pin change would)"


def write(catalog: Catalog) -> None:
    """Mirror the catalog's pins, issuers, packs and finished jobs (beside it), unless a restore from it is
    pending."""
    with catalog.transaction():  # the write lock: two processes cannot put an older snapshot over a newer one
        if restore_pending(catalog):
            return
        text = json.dumps(snapshot(catalog), indent=1, sort_keys=True) + "\n"
        path = catalog.path.parent / MIRROR_NAME
        try:
            if path.read_text() == text:
                return
        except (OSError, UnicodeDecodeError):
            pass
        durable.atomic_write(path, text)


def read(path: Path) -> Mirror:
    try:
        d = json.loads(path.read_bytes())
        if d.get("format") != FORMAT:
            raise ValueError(f"format {d.get('format')!r}, this build reads {FORMAT}")
        pins = tuple(Pin(str(s), str(r), str(ref), int(t)) for s, r, ref, t in d["pins"])
        if bad := [p.reason for p in pins if p.reason not in PIN_REASONS]:
            raise ValueError(f"pin reason {bad[0]!r} is not one of {', '.join(PIN_REASONS)}")
        hashes = {str(k): (None if v is None else str(v)) for k, v in d["pinned_sha256"].items()}
        issuers = {str(k): (int(v), int(t)) for k, (v, t) in d["issuers"].items()}
        packs = tuple(tuple(r) for r in d.get("packs", []))
        if bad_rows := [r for r in packs if len(r) != len(PACK_COLUMNS)]:
            raise ValueError(f"a pack row of {len(bad_rows[0])} fields, not {len(PACK_COLUMNS)}")
        jobs = tuple(tuple(r) for r in d.get("jobs", []))  # mirrors written before jobs were kept have none
        if bad_rows := [r for r in jobs if len(r) != len(JOB_COLUMNS)]:
            raise ValueError(f"a job row of {len(bad_rows[0])} fields, not {len(JOB_COLUMNS)}")
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as e:
        raise BadInput(f"catalog mirror {path} is unreadable ({e})") from None
    return Mirror(pins, hashes, issuers, packs, jobs)


def restore_pending(catalog: Catalog) -> bool:
    return catalog.db.execute("SELECT 1 FROM meta WHERE key = ?", (_PENDING_KEY,)).fetchone() is not None


def begin_restore(catalog: Catalog) -> Mirror | None:
    """At every open: a catalog with no pin, issuer or pack beside a mirror that has some was made new
    (or lost them all at once): issuers and packs back now, before any pack is checked; pins marked
    pending.
    Decided from the state, not from the open that made the catalog, so a crash in between changes
    nothing. Raises BadInput when the mirror cannot be read (the caller keeps it aside)."""
    path = catalog.path.parent / MIRROR_NAME
    if restore_pending(catalog) or not path.exists():
        return None
    if catalog.db.execute("SELECT EXISTS (SELECT 1 FROM pins) OR EXISTS (SELECT 1 FROM issuers) "
                          "OR EXISTS (SELECT 1 FROM packs)").fetchone()[0]:
        return None
    mirror = read(path)
    if not mirror.pins and not mirror.issuers and not mirror.packs:
        return None
    with catalog.transaction():
        for issuer, (version, trusted_ns) in mirror.issuers.items():
            catalog.db.execute("INSERT INTO issuers VALUES (?, ?, ?) ON CONFLICT (issuer) DO UPDATE SET "
                               "last_version = MAX(issuers.last_version, excluded.last_version), "
                               "last_trusted_ns = MAX(issuers.last_trusted_ns, excluded.last_trusted_ns)",
                               (issuer, version, trusted_ns))
        for row in mirror.packs:
            values = dict(zip(PACK_COLUMNS, row))
            if values["state"] == "running":  # its job went with the catalog: it runs again, from the start
                values["state"] = "queued"
            catalog.db.execute(f"INSERT OR IGNORE INTO packs ({', '.join(PACK_COLUMNS)}) VALUES "
                               f"({', '.join('?' * len(PACK_COLUMNS))})", list(values.values()))
        for row in mirror.jobs:  # their explicit ids move AUTOINCREMENT past them: a new job never reuses one
            catalog.db.execute(f"INSERT OR IGNORE INTO jobs ({', '.join(JOB_COLUMNS)}) VALUES "
                               f"({', '.join('?' * len(JOB_COLUMNS))})", row)
        catalog.db.execute("INSERT OR REPLACE INTO meta VALUES (?, 'pending')", (_PENDING_KEY,))
    log.warning("event=catalog_mirror_restoring issuers=%d packs=%d jobs=%d pins=%d", len(mirror.issuers),
                len(mirror.packs), len(mirror.jobs), len(mirror.pins))
    return mirror


def finish_restore(catalog: Catalog) -> Restored | None:
    """Pins back onto the sequences the catalog now holds with the content they were pinned with.
    Raises BadInput when the mirror cannot be read (the caller keeps it aside, then calls give_up)."""
    if not restore_pending(catalog):
        return None
    mirror = read(catalog.path.parent / MIRROR_NAME)
    restored, missing = 0, set()
    with catalog.transaction():
        for pin in mirror.pins:
            row = catalog.sequence(pin.sequence_id)
            want = mirror.pinned_sha256.get(pin.sequence_id)
            if row is None or row.state != "complete" or (want is not None and row.content_sha256 != want):
                missing.add(pin.sequence_id)
                continue
            catalog.add_pin(pin)
            restored += 1
        give_up(catalog)
    log.warning("event=catalog_mirror_restored pins=%d not_restored=%s", restored, ",".join(sorted(missing)) or "-")
    return Restored(restored, tuple(sorted(missing)))


def give_up(catalog: Catalog) -> None:
    catalog.db.execute("DELETE FROM meta WHERE key = ?", (_PENDING_KEY,))
