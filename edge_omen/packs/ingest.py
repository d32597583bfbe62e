"""Vehicle side, step two: check what a verified pack means, then take it in whole or not at all.

Semantic checks: every sequence complete and readable, its annotations finite with positive sizes,
its classes exactly the declared ones; the pack built for the classes the vehicle will have when it
is processed (its taxonomy); a base pack's model holding the manifest's classes. Ingest is journalled
in the catalog: the pack's row is 'ingesting' while files are added, and becomes 'queued' (the
daemon's queue, in order) in one transaction at the end; a crash in between is rolled back at
start-up (`recover_interrupted`) and the pack, still in the inbox, is processed again. A rejected
pack is moved to quarantine beside a reason file, and the store is left as it was.
"""

from __future__ import annotations

import errno
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from .. import durable
from ..errors import BadInput, DiskError, EdgeOmenError
from ..metrics.classes import AV2_CATEGORIES
from ..sequence.reader import SequenceReader
from ..store.labels import from_json as label_set_from_json
from ..store.store import Store
from .keys import TrustStore
from .manifest import Manifest, PackRejected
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


def pack_dir(store: Store, pack_id: str) -> Path:
    """Where a pack's model and segmenter files are kept once ingested."""
    return store.root / "packs" / pack_id


def process(pack: Path, store: Store, trust: TrustStore, quarantine_dir: Path, *, limits: Limits = Limits(),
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
        _quarantine(pack, store, quarantine_dir, e, now)
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    durable.durable_unlink(pack)  # taken in: the inbox copy is no longer needed
    log.info("event=pack_accepted id=%s kind=%s version=%d sequences=%d", accepted.pack_id, accepted.kind,
             accepted.version, len(accepted.sequences))
    return accepted


# --- semantic checks -------------------------------------------------------------------------------


def check(vp: VerifiedPack, store: Store) -> tuple[str, ...]:
    """Everything a pack's content must satisfy; returns the vehicle's classes after it."""
    m = vp.manifest
    have = expected_classes(store)
    if m.kind == "base":
        if m.new_classes:
            raise PackRejected("malformed_manifest", "a base pack declares its classes in `classes`, not new_classes")
        _check_model(vp)
        allowed = set(m.classes)
    else:
        if have is None:
            raise PackRejected("not_provisioned", f"a {m.kind} pack needs a base pack first")
        if m.classes != have:
            raise PackRejected("wrong_taxonomy", f"built for classes {list(m.classes)}, the vehicle will have "
                               f"{list(have)}", "rebuild the pack for this vehicle's classes")
        if m.kind == "class" and not m.new_classes:
            raise PackRejected("malformed_manifest", "a class pack declares no new classes")
        for c in m.new_classes:
            if c.name in m.classes:
                raise PackRejected("unknown_class", f"new class {c.name!r} is already one of the vehicle's")
            if c.av2 not in AV2_CATEGORIES:
                raise PackRejected("unknown_class", f"new class {c.name!r} maps to {c.av2!r}, not an av2 category")
        allowed = {c.name for c in m.new_classes}
    for f in m.files:
        if f.role in ("train", "replay", "validation"):
            _check_sequence(vp.staged[f.path], f.path, allowed if m.kind != "base" else set(m.classes))
            _check_unique(vp.staged[f.path], f, store)
    if m.kind == "labels":
        for f in m.files_with("labels"):
            _check_labels(vp.staged[f.path], f, store, allowed)
    for f in m.files_with("masks"):
        if f.sequence_sha256 is None:
            raise PackRejected("malformed_manifest", f"{f.path}: masks must name their sequence's SHA-256")
    return m.all_classes


def _check_model(vp: VerifiedPack) -> None:
    from ..model.checkpoint import read_meta

    models = vp.manifest.files_with("model")
    if len(models) != 1:
        raise PackRejected("malformed_manifest", f"a base pack holds exactly one model, not {len(models)}")
    try:
        meta = read_meta(vp.staged[models[0].path])
    except BadInput as e:
        raise PackRejected("bad_model", f"{models[0].path}: {e}") from None
    if tuple(meta.classes) != vp.manifest.classes:
        raise PackRejected("wrong_taxonomy", f"the model's classes {meta.classes} differ from the manifest's "
                           f"{list(vp.manifest.classes)}")


def _check_sequence(path: Path, name: str, allowed: set[str]) -> None:
    try:
        reader = SequenceReader(path)
        labelled = set(reader.meta.annotated_classes)
        if not labelled <= allowed:
            raise PackRejected("unknown_class", f"{name} is annotated for {sorted(labelled - allowed)}, which the "
                               f"manifest does not declare")
        for kf in reader.keyframes(with_images=False, with_gt=False):
            for b in kf.boxes or ():
                problems = b.problems()
                if problems:
                    raise PackRejected("bad_annotation", f"{name} keyframe {kf.index}, track {b.track_id}: "
                                       + "; ".join(problems))
                if b.label not in labelled:
                    raise PackRejected("unknown_class", f"{name} keyframe {kf.index} has a {b.label!r} box, not among "
                                       f"its annotated classes {sorted(labelled)}")
        state = reader.scan_state
    except PackRejected:
        raise
    except BadInput as e:
        raise PackRejected("unreadable_sequence", f"{name}: {e}") from None
    if state is None or not state.complete:
        raise PackRejected("unreadable_sequence", f"{name} is torn ({state.tail_problem if state else 'unread'})")


def _check_unique(path: Path, entry: object, store: Store) -> None:
    """A sequence id names one content on the vehicle: a pack may bring it again, never change it."""
    seq_id = SequenceReader(path).meta.sequence_id
    have = store.catalog.sequence(seq_id)
    if have is not None and have.content_sha256 != getattr(entry, "sha256"):
        raise PackRejected("conflict", f"{getattr(entry, 'path')} is sequence {seq_id}, which this vehicle already "
                           f"holds with other content", "sequence ids must be unique across the fleet")


def _check_labels(path: Path, entry: object, store: Store, allowed: set[str]) -> None:
    seq_hash = getattr(entry, "sequence_sha256")
    if seq_hash is None or store.find_by_hash(seq_hash) is None:
        raise PackRejected("missing_sequence", f"{getattr(entry, 'path')} labels sequence {seq_hash}, which this "
                           f"vehicle does not have")
    try:
        ls = label_set_from_json(json.loads(path.read_text()), getattr(entry, "path"))
    except (ValueError, UnicodeDecodeError) as e:
        raise PackRejected("bad_annotation", f"{getattr(entry, 'path')} is not JSON: {e}") from None
    except BadInput as e:
        raise PackRejected("bad_annotation", str(e)) from None
    if not set(ls.classes) <= allowed:
        raise PackRejected("unknown_class", f"{getattr(entry, 'path')} labels {sorted(set(ls.classes) - allowed)}, "
                           f"not declared as new classes")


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
            store.pin(row.id, PIN_FOR_ROLE[f.role], m.pack_id)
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
            from ..store.labels import LabelSet

            ls = LabelSet(sequence_id=target.id, name=f"pack-{m.pack_id}", classes=ls.classes,
                          producer={"kind": "pack", "pack_id": m.pack_id, "issuer": m.issuer, **ls.producer},
                          keyframes=ls.keyframes)
            label_sets.append(store.write_label_set(ls).file)
    with cat.transaction():
        cat.db.execute("UPDATE packs SET state = 'queued', queued_ns = ? WHERE pack_id = ?", (now, m.pack_id))
        cat.db.execute("INSERT INTO issuers VALUES (?, ?, ?) ON CONFLICT (issuer) DO UPDATE SET "
                       "last_version = excluded.last_version, "
                       "last_trusted_ns = MAX(issuers.last_trusted_ns, excluded.last_trusted_ns)",
                       (m.issuer, m.version, m.created_ns))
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
        store.unpin(pin.sequence_id, pin.reason, pack_id)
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
    log.warning("event=pack_ingest_rolled_back id=%s", pack_id)


def _quarantine(pack: Path, store: Store, quarantine_dir: Path, e: PackRejected, now: int) -> None:
    folder = durable.make_dirs(quarantine_dir)
    dst = folder / pack.name
    n = 1
    while dst.exists():
        dst = folder / f"{pack.name}.{n}"
        n += 1
    durable.atomic_write_json(dst.with_name(dst.name + ".reason.json"),
                              {"pack": pack.name, "code": e.code, "reason": e.message, "at_ns": now})
    if pack.exists():
        try:
            durable.durable_replace(pack, dst)
        except OSError as err:
            if err.errno != errno.EXDEV:
                raise
            with open(pack, "rb") as src, durable.create_file(dst) as out:  # another filesystem: copy
                shutil.copyfileobj(src, out, 1 << 20)
                durable.fsync_file(out)
            durable.fsync_dir(dst.parent)
            durable.durable_unlink(pack)
        durable.fsync_dir(pack.parent)
    with store.catalog.transaction():
        store.catalog.db.execute("INSERT INTO pack_rejections VALUES (?, ?, ?, ?)", (str(dst), e.code, e.message, now))
    log.warning("event=pack_rejected file=%s code=%s quarantined=%s", pack.name, e.code, dst)
