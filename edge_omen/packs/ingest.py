"""Vehicle side, step two: check what a verified pack means, then take it in whole or not at all.

Semantic checks: the payload's own (content.py: every sequence complete and readable, its
annotations finite with positive sizes, its classes the declared ones; a base pack's model holding
the manifest's classes), then the vehicle's: the pack built for the classes the vehicle will have
when it is processed (its taxonomy), its sequences not clashing with ones held, its label sets'
sequences present. Ingest is journalled in the catalog: the pack's row is 'ingesting' while files
are added, and becomes 'queued' (the daemon's queue, in order) in one transaction at the end; a
crash in between is rolled back at start-up (`recover_interrupted`) and the pack, still in the
inbox, is processed again. A rejected pack is moved to quarantine beside a reason file, and the
store is left as it was.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from .. import durable
from ..errors import DiskError, EdgeOmenError
from ..sequence.reader import SequenceReader
from ..store.labels import LabelSet
from ..store.labels import from_json as label_set_from_json
from ..store.store import Store
from .content import check_content
from .files import pack_dir
from .keys import TrustStore
from .manifest import PackRejected
from .quarantine import Quarantine
from .verify import IssuerState, Limits, VerifiedPack, verify_pack

log = logging.getLogger("edge_omen.packs")

PIN_FOR_ROLE = {"train": "pack", "replay": "replay", "validation": "validation"}


@dataclass(frozen=True)
class Accepted:
    pack_id: str
    kind: str
    version: int
    sequences: list[str]
    label_sets: list[str]
    classes: tuple[str, ...]  # the vehicle's classes once this pack is applied


def expected_classes(store: Store) -> tuple[str, ...] | None:
    """The classes the vehicle will have once every queued pack is applied (None: not provisioned)."""
    row = store.catalog.db.execute(
        "SELECT classes FROM packs WHERE kind IN ('base', 'class') AND state IN ('queued', 'running', 'done') "
        "ORDER BY queued_ns DESC LIMIT 1").fetchone()
    return None if row is None else tuple(json.loads(row[0]))


def issuer_states(store: Store) -> dict[str, IssuerState]:
    return {r[0]: IssuerState(r[1], r[2]) for r in store.catalog.db.execute("SELECT * FROM issuers")}


def process(pack: Path, store: Store, trust: TrustStore, quarantine: Quarantine, *, limits: Limits = Limits(),
            now_ns: int | None = None) -> Accepted:
    """Verify, check and ingest one pack from the inbox; on refusal quarantine it and raise PackRejected."""
    now = time.time_ns() if now_ns is None else now_ns
    staging = durable.make_dirs(store.root / "staging") / f"{pack.name}.{now}"
    try:
        vp = verify_pack(pack, trust, staging, now_ns=now, issuers=issuer_states(store), limits=limits)
        if store.catalog.db.execute("SELECT 1 FROM packs WHERE pack_id = ?", (vp.manifest.pack_id,)).fetchone():
            raise PackRejected("replayed", f"pack id {vp.manifest.pack_id} was already accepted")
        classes = check(vp, store)
        try:
            accepted = _ingest(vp, store, classes, now)
        except DiskError:
            _roll_back(store, vp.manifest.pack_id)
            raise  # not the pack's fault: it stays in the inbox and is tried again
        except EdgeOmenError as e:
            _roll_back(store, vp.manifest.pack_id)
            raise PackRejected("ingest_failed", str(e)) from None
    except PackRejected as e:
        dst = quarantine.keep(pack, store, e, now)
        log.warning("event=pack_rejected file=%s code=%s quarantined=%s", pack.name, e.code, dst)
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    durable.durable_unlink(pack)  # taken in: the inbox copy is no longer needed
    log.info("event=pack_accepted id=%s kind=%s version=%d sequences=%d", accepted.pack_id, accepted.kind,
             accepted.version, len(accepted.sequences))
    return accepted


# --- semantic checks -------------------------------------------------------------------------------


def check(vp: VerifiedPack, store: Store) -> tuple[str, ...]:
    """Everything a pack's content must satisfy on this vehicle; returns the vehicle's classes after it."""
    m = vp.manifest
    if m.kind != "base":
        have = expected_classes(store)
        if have is None:
            raise PackRejected("not_provisioned", f"a {m.kind} pack needs a base pack first")
        if m.classes != have:
            raise PackRejected("wrong_taxonomy", f"built for classes {list(m.classes)}, the vehicle will have "
                               f"{list(have)}", "rebuild the pack for this vehicle's classes")
    check_content(m, vp.staged)
    for f in m.files:
        if f.role in ("train", "replay", "validation"):
            _check_unique(vp.staged[f.path], f, store)
        elif f.role == "labels" and (f.sequence_sha256 is None or store.find_by_hash(f.sequence_sha256) is None):
            raise PackRejected("missing_sequence", f"{f.path} labels sequence {f.sequence_sha256}, which this "
                               f"vehicle does not have")
    return m.all_classes


def _check_unique(path: Path, entry: object, store: Store) -> None:
    """A sequence id names one content on the vehicle: a pack may bring it again, never change it."""
    seq_id = SequenceReader(path).meta.sequence_id
    have = store.catalog.sequence(seq_id)
    if have is not None and have.content_sha256 != getattr(entry, "sha256"):
        raise PackRejected("conflict", f"{getattr(entry, 'path')} is sequence {seq_id}, which this vehicle already "
                           f"holds with other content", "sequence ids must be unique across the fleet")


# --- ingest ------------------------------------------------------------------------------------------


def _ingest(vp: VerifiedPack, store: Store, classes: tuple[str, ...], now: int) -> Accepted:
    m = vp.manifest
    cat = store.catalog
    with cat.transaction():
        cat.db.execute("INSERT INTO packs (pack_id, issuer, version, kind, state, classes, manifest, file_sha256, "
                       "received_ns) VALUES (?, ?, ?, ?, 'ingesting', ?, ?, ?, ?)",
                       (m.pack_id, m.issuer, m.version, m.kind, json.dumps(list(classes)),
                        vp.manifest_bytes.decode(), vp.file_sha256, now))
    sequences, label_sets = [], []
    for f in m.files:
        src = vp.staged[f.path]
        if f.role in PIN_FOR_ROLE:
            row = store.add_file(src, source="pack")
            store.pin(row.id, PIN_FOR_ROLE[f.role], m.pack_id, mirrored=False)
            sequences.append(row.id)
        elif f.role in ("model", "segmenter"):
            folder = durable.make_dirs(pack_dir(store, m.pack_id))
            durable.atomic_write(folder / Path(f.path).name, src.read_bytes())
        elif f.role == "masks":
            folder = durable.make_dirs(pack_dir(store, m.pack_id) / "masks")
            durable.atomic_write(folder / f"{f.sequence_sha256}.npz", src.read_bytes())
        elif f.role == "labels":
            target = store.find_by_hash(f.sequence_sha256)  # type: ignore[arg-type]
            assert target is not None  # checked above
            ls = label_set_from_json(json.loads(src.read_text()), f.path)
            ls = LabelSet(sequence_id=target.id, name=f"pack-{m.pack_id}", classes=ls.classes,
                          producer={"kind": "pack", "pack_id": m.pack_id, "issuer": m.issuer, **ls.producer},
                          keyframes=ls.keyframes)
            label_sets.append(store.write_label_set(ls).file)
            # a recorded drive is evicted oldest first: kept until the step the labels are for
            store.pin(target.id, "pack", m.pack_id, mirrored=False)
    with cat.transaction():
        cat.db.execute("UPDATE packs SET state = 'queued', queued_ns = ? WHERE pack_id = ?", (now, m.pack_id))
        cat.db.execute("INSERT INTO issuers VALUES (?, ?, ?) ON CONFLICT (issuer) DO UPDATE SET "
                       "last_version = excluded.last_version, "
                       "last_trusted_ns = MAX(issuers.last_trusted_ns, excluded.last_trusted_ns)",
                       (m.issuer, m.version, m.created_ns))
    store.write_mirror()
    return Accepted(m.pack_id, m.kind, m.version, sequences, label_sets, classes)


def recover_interrupted(store: Store) -> list[str]:
    """Roll back packs whose ingest a crash interrupted (their inbox copy is processed again)."""
    rolled = []
    for (pack_id,) in store.catalog.db.execute("SELECT pack_id FROM packs WHERE state = 'ingesting'").fetchall():
        _roll_back(store, pack_id)
        rolled.append(pack_id)
    shutil.rmtree(store.root / "staging", ignore_errors=True)
    return rolled


def _roll_back(store: Store, pack_id: str) -> None:
    """Undo a partial ingest: what the pack added (and nothing else holds) goes, then its row."""
    cat = store.catalog
    row = cat.db.execute("SELECT received_ns FROM packs WHERE pack_id = ?", (pack_id,)).fetchone()
    since = row[0] if row else 0
    for pin in [p for p in cat.pins() if p.ref == pack_id]:
        store.unpin(pin.sequence_id, pin.reason, pack_id, mirrored=False)
        seq = cat.sequence(pin.sequence_id)
        if seq is not None and not cat.pins(seq.id) and seq.source == "pack" and seq.added_ns >= since:
            store.delete(seq.id)
    for ls in cat.label_sets(name=f"pack-{pack_id}"):
        durable.durable_unlink(store.root / ls.file)
        with cat.transaction():
            cat.db.execute("DELETE FROM label_sets WHERE file = ?", (ls.file,))
    shutil.rmtree(pack_dir(store, pack_id), ignore_errors=True)
    with cat.transaction():
        cat.db.execute("DELETE FROM packs WHERE pack_id = ?", (pack_id,))
    store.write_mirror()
    log.warning("event=pack_ingest_rolled_back id=%s", pack_id)
