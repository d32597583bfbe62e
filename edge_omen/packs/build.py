"""Fleet side: build a signed pack, and push it into a vehicle's inbox without it ever seeing half a file.

A pack is one tar file (optionally zstd-compressed): `manifest.json`, then `manifest.sig` (the raw
Ed25519 signature of the manifest's exact bytes), then the payload files in manifest order. The
tar is deterministic (sorted, no owners, fixed times), so the same inputs give the same pack.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import tarfile
import time
from dataclasses import dataclass
from pathlib import Path

import zstandard

from .. import durable
from ..errors import BadInput, require_file
from ..store.store import file_sha256
from .content import check_content
from .keys import key_id, load_private
from .manifest import MANIFEST_NAME, SIGNATURE_NAME, FileEntry, Manifest, NewClass, PackRejected, parse

DAY_NS = 86_400 * 10**9
ROLE_DIRS = {"model": "model", "segmenter": "segmenter", "train": "sequences", "replay": "replay",
             "validation": "validation", "masks": "masks", "labels": "labels"}


@dataclass(frozen=True)
class PayloadFile:
    src: Path
    role: str
    sequence_sha256: str | None = None  # labels and masks: the sequence on the vehicle they belong to


def build_pack(out: str | os.PathLike[str], *, kind: str, pack_id: str, version: int, key: str | os.PathLike[str],
               classes: tuple[str, ...], files: list[PayloadFile], new_classes: tuple[NewClass, ...] = (),
               training: dict[str, float] | None = None, valid_days: float = 30.0, compress: bool = True,
               created_ns: int | None = None, check: bool = True) -> Manifest:
    """Write a signed pack to `out` (atomically) and return its manifest.

    First the vehicle's own checks run on the manifest and the source files (content.py), so a pack
    every vehicle would refuse is never signed; `check=False` skips the content checks, to make the
    packs a faulty or hostile builder would (the vehicle's tests)."""
    private = load_private(key)
    created = time.time_ns() if created_ns is None else created_ns
    entries, names = [], set()
    for f in files:
        require_file(f.src, f.role)
        name = f"payload/{ROLE_DIRS[f.role]}/{f.src.name}"
        if name in names:
            raise BadInput(f"two {f.role} files are both named {f.src.name}")
        names.add(name)
        entries.append(FileEntry(path=name, bytes=f.src.stat().st_size, sha256=file_sha256(f.src), role=f.role,
                                 sequence_sha256=f.sequence_sha256))
    manifest = Manifest(kind=kind, pack_id=pack_id, issuer=key_id(private.public_key()), version=version,  # type: ignore[arg-type]
                        created_ns=created, expires_ns=created + int(valid_days * DAY_NS), classes=tuple(classes),
                        new_classes=new_classes, files=tuple(entries), training=dict(training or {}))
    data = manifest.to_json()
    try:
        parse(data)
        if check:
            check_content(manifest, {e.path: f.src for f, e in zip(files, entries)})
    except PackRejected as e:
        raise BadInput(f"not building {out}: every vehicle would refuse it ({e.code}): {e.reason}", e.hint) from None
    signature = private.sign(data)
    out = Path(out)
    tmp = out.with_name(f".{out.name}{durable.TEMP_SUFFIX}")
    mtime = created // 10**9
    try:
        with durable.create_file(tmp, named=out) as raw:
            sink = zstandard.ZstdCompressor(level=3).stream_writer(raw, closefd=False) if compress else raw
            with tarfile.open(fileobj=sink, mode="w|", format=tarfile.PAX_FORMAT) as tar:
                _add_bytes(tar, MANIFEST_NAME, data, mtime)
                _add_bytes(tar, SIGNATURE_NAME, signature, mtime)
                for f, e in zip(files, entries):
                    info = _info(e.path, e.bytes, mtime)
                    with open(f.src, "rb") as src:
                        tar.addfile(info, src)
            if compress:
                sink.close()
            durable.fsync_file(raw)
        durable.durable_replace(tmp, out)
    except OSError as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise durable.os_error(e, out) from e
    return manifest


def push(pack: str | os.PathLike[str], inbox: str | os.PathLike[str]) -> Path:
    """Copy a pack into an inbox under a temporary name, fsync, then rename: never half a file there."""
    pack, inbox = Path(pack), durable.make_dirs(inbox)
    require_file(pack, "pack")
    dst = inbox / pack.name
    tmp = inbox / f".{pack.name}{durable.TEMP_SUFFIX}"
    with open(pack, "rb") as src, durable.create_file(tmp, named=dst) as out:
        shutil.copyfileobj(src, out, 1 << 20)
        durable.fsync_file(out)
    durable.durable_replace(tmp, dst)
    return dst


def _info(name: str, size: int, mtime: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, mtime, 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes, mtime: int) -> None:
    tar.addfile(_info(name, len(data), mtime), io.BytesIO(data))
