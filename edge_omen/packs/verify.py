"""Vehicle side, step one: verify a pack before trusting a byte of it.

Order (TUF-style): the signature over the manifest's exact bytes by a trusted key, before the
manifest is parsed; then the version against the last accepted from that issuer (no replays, no
rollbacks) and the expiry against the latest trusted time; then every payload member, streamed:
a plain regular file, at a safe path, listed in the manifest, with the listed length and SHA-256,
within the size caps — and nothing unlisted, nothing missing. Payload files land in a staging
directory the caller owns; nothing is unpacked by tarfile itself.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tarfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Mapping

import zstandard

from ..errors import require_file
from .keys import TrustStore
from .manifest import MANIFEST_NAME, SIGNATURE_NAME, Manifest, PackRejected, parse

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
MAX_MANIFEST_BYTES = 4 * 1024 * 1024
SIGNATURE_BYTES = 64
COPY_BLOCK = 1 << 20
_ENDED = ("unexpected end of data", "truncated header", "empty header", "empty file")  # tarfile: out of data


@dataclass(frozen=True)
class Limits:
    max_pack_bytes: int = 8 * 1024**3
    max_member_bytes: int = 4 * 1024**3
    max_unpacked_bytes: int = 16 * 1024**3
    max_members: int = 20_000

    @classmethod
    def from_config(cls, packs: Any) -> Limits:
        return cls(packs.max_pack_bytes, packs.max_member_bytes, packs.max_unpacked_bytes, packs.max_members)


@dataclass(frozen=True)
class IssuerState:
    last_version: int = 0
    last_trusted_ns: int = 0


@dataclass(frozen=True)
class VerifiedPack:
    manifest: Manifest
    manifest_bytes: bytes
    staged: dict[str, Path]  # payload path -> staged file
    file_sha256: str  # of the pack file itself


class _Capped(io.RawIOBase):
    """A stream that refuses to yield more than `cap` bytes: a decompression bomb stops here."""

    def __init__(self, inner: BinaryIO, cap: int) -> None:
        self.inner, self.cap, self.count = inner, cap, 0

    def readable(self) -> bool:
        return True

    def readinto(self, b: bytearray) -> int:  # type: ignore[override]
        data = self.inner.read(len(b))
        self.count += len(data)
        if self.count > self.cap:
            raise PackRejected("bomb", f"pack unpacks to more than {self.cap} bytes")
        b[: len(data)] = data
        return len(data)


def verify_pack(path: str | os.PathLike[str], trust: TrustStore, staging: Path, *, now_ns: int,
                issuers: Mapping[str, IssuerState] | None = None, limits: Limits = Limits()) -> VerifiedPack:
    """Verify `path` completely, staging its payload under `staging`; raises PackRejected with a code."""
    path = Path(path)
    require_file(path, "pack")
    size = path.stat().st_size
    if size > limits.max_pack_bytes:
        raise PackRejected("oversize", f"pack file is {size} bytes, more than the {limits.max_pack_bytes} allowed")
    file_hash = hashlib.sha256()
    with open(path, "rb") as raw:
        magic = raw.read(4)
        raw.seek(0)
        hashed = _Hashing(raw, file_hash)
        stream: BinaryIO = hashed  # type: ignore[assignment]
        zstd = magic == ZSTD_MAGIC
        if zstd:
            stream = zstandard.ZstdDecompressor().stream_reader(hashed, read_across_frames=True)  # type: ignore[assignment]
        unpacked = _Capped(stream, limits.max_unpacked_bytes)
        capped = io.BufferedReader(unpacked, COPY_BLOCK)
        try:
            tar = tarfile.open(fileobj=capped, mode="r|")
        except (tarfile.ReadError, EOFError, zstandard.ZstdError) as e:
            raise _unreadable(e, size, unpacked.count, zstd, first=True) from None
        try:
            with tar:
                manifest, manifest_bytes = _signed_manifest(tar, trust)
                _check_freshness(manifest, (issuers or {}).get(manifest.issuer, IssuerState()), now_ns)
                staged = _stage_payload(tar, manifest, staging, limits)
            while raw.read(COPY_BLOCK):
                pass  # hash the rest (tar padding) so file_sha256 covers the whole file
        except (tarfile.ReadError, EOFError, zstandard.ZstdError) as e:
            raise _unreadable(e, size, unpacked.count, zstd, first=False) from None
    return VerifiedPack(manifest, manifest_bytes, staged, file_hash.hexdigest())


def _unreadable(e: Exception, size: int, unpacked: int, zstd: bool, first: bool) -> PackRejected:
    """Name why tarfile or zstd gave up. A cut-off pack still begins with a tar header, so only a first
    header that is there but is no tar header shows the file was never a pack; a zstd stream cut short
    ends quietly, so running out of data, after any number of records, means the file was cut off."""
    what = f"pack file ({size} bytes)"
    if isinstance(e, zstandard.ZstdError):
        return PackRejected("truncated_pack", f"{what} is damaged: its zstd stream is corrupt after {unpacked} "
                            f"unpacked bytes ({e})", "copy the pack again")
    if first and str(e) in ("invalid header", "bad checksum"):
        shape = "is zstd-compressed, but not a tar inside" if zstd else "is neither a tar nor a zstd-compressed tar"
        return PackRejected("not_a_pack", f"{what} {shape}: its first 512 bytes{' unpacked' if zstd else ''} are "
                            f"no tar header ({e})", "name a pack that `edge-omen pack build` wrote")
    if size == 0:
        return PackRejected("truncated_pack", f"{what} is empty", "copy the pack again")
    if not isinstance(e, EOFError) and str(e) not in _ENDED:
        return PackRejected("truncated_pack", f"{what} is damaged: a tar header after {unpacked} "
                            f"{'unpacked ' if zstd else ''}bytes is corrupt ({e})", "copy the pack again")
    if zstd and unpacked == 0:
        return PackRejected("truncated_pack", f"{what} is cut off: its zstd stream ends inside its first block",
                            "copy the pack again")
    where = "inside its first tar header" if first else "inside a member"
    return PackRejected("truncated_pack", f"{what} is cut off: it ends after {unpacked} "
                        f"{'unpacked ' if zstd else ''}bytes, {where} ({e})", "copy the pack again")


class _Hashing(io.RawIOBase):
    def __init__(self, inner: BinaryIO, h: "hashlib._Hash") -> None:
        self.inner, self.h = inner, h

    def readable(self) -> bool:
        return True

    def readinto(self, b: bytearray) -> int:  # type: ignore[override]
        data = self.inner.read(len(b))
        self.h.update(data)
        b[: len(data)] = data
        return len(data)

    def read(self, n: int = -1) -> bytes:
        data = self.inner.read(n)
        self.h.update(data)
        return data


def _member_bytes(tar: tarfile.TarFile, m: tarfile.TarInfo, cap: int) -> bytes:
    f = tar.extractfile(m)
    if f is None or m.size > cap:
        raise PackRejected("malformed_manifest", f"{m.name} is not a small regular file")
    return f.read()


def _signed_manifest(tar: tarfile.TarFile, trust: TrustStore) -> tuple[Manifest, bytes]:
    first = tar.next()
    if first is None or first.name != MANIFEST_NAME or not first.isreg():
        raise PackRejected("not_a_pack", f"the first member is {first.name if first else 'missing'!r}, "
                           f"not {MANIFEST_NAME}")
    data = _member_bytes(tar, first, MAX_MANIFEST_BYTES)
    second = tar.next()
    if second is None or second.name != SIGNATURE_NAME or not second.isreg():
        raise PackRejected("unsigned", f"no {SIGNATURE_NAME} follows the manifest")
    signature = _member_bytes(tar, second, SIGNATURE_BYTES)
    verdicts = {kid: trust.verify(kid, data, signature) for kid in trust.keys}
    good = [kid for kid, ok in verdicts.items() if ok]
    if not good:
        claimed = _claimed_issuer(data)
        if claimed not in trust.keys:
            raise PackRejected("unknown_key", f"signed by {claimed or 'an unnamed issuer'}, which is not in the "
                               f"trust store", f"add its public key to {trust.dir} if it is the fleet's")
        raise PackRejected("bad_signature", f"the signature does not match the manifest of issuer {claimed}",
                           "the manifest or its signature was altered")
    manifest = parse(data)
    if manifest.issuer not in good:
        raise PackRejected("bad_signature", f"manifest names issuer {manifest.issuer} but is signed by {good[0]}")
    return manifest, data


def _claimed_issuer(data: bytes) -> str | None:
    try:
        d = json.loads(data)
        return str(d.get("issuer")) if isinstance(d, dict) else None
    except (ValueError, UnicodeDecodeError):
        return None


def _check_freshness(m: Manifest, state: IssuerState, now_ns: int) -> None:
    if m.version == state.last_version:
        raise PackRejected("replayed", f"version {m.version} from issuer {m.issuer} was already accepted")
    if m.version < state.last_version:
        raise PackRejected("rollback", f"version {m.version} is older than the accepted {state.last_version}")
    trusted_now = max(now_ns, state.last_trusted_ns)
    if m.expires_ns <= trusted_now:
        raise PackRejected("expired", f"pack expired at {m.expires_ns} ns (trusted time {trusted_now} ns)")


def _stage_payload(tar: tarfile.TarFile, m: Manifest, staging: Path, limits: Limits) -> dict[str, Path]:
    listed = {f.path: f for f in m.files}
    if len(listed) > limits.max_members:
        raise PackRejected("oversize", f"{len(listed)} payload files, more than the {limits.max_members} allowed")
    staged: dict[str, Path] = {}
    i = -1
    while (member := tar.next()) is not None:  # not `for m in tar`: that starts again at the manifest
        i += 1
        name = member.name
        if i >= limits.max_members:
            raise PackRejected("oversize", f"more than {limits.max_members} payload members")
        if name.startswith("/") or ".." in name.split("/") or "\\" in name:
            raise PackRejected("unsafe_path", f"member {name!r} would land outside the pack")
        if member.issym() or member.islnk():
            raise PackRejected("link_member", f"member {name!r} is a link")
        if not member.isreg():
            raise PackRejected("unsafe_member", f"member {name!r} is not a regular file")
        if member.size > limits.max_member_bytes:
            raise PackRejected("oversize", f"member {name!r} is {member.size} bytes, more than the "
                               f"{limits.max_member_bytes} allowed")
        entry = listed.get(name)
        if entry is None:
            raise PackRejected("extra_member", f"member {name!r} is not listed in the manifest")
        if name in staged:
            raise PackRejected("extra_member", f"member {name!r} appears twice")
        if member.size != entry.bytes:
            raise PackRejected("tampered", f"{name} is {member.size} bytes, the manifest says {entry.bytes}")
        dst = staging / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        h = hashlib.sha256()
        src = tar.extractfile(member)
        assert src is not None
        with open(dst, "wb") as out:
            while block := src.read(COPY_BLOCK):
                h.update(block)
                out.write(block)
        if h.hexdigest() != entry.sha256:
            raise PackRejected("tampered", f"{name} does not match its SHA-256 in the manifest")
        staged[name] = dst
    missing = sorted(set(listed) - set(staged))
    if missing:
        raise PackRejected("missing_member", f"listed but absent: {', '.join(missing)}")
    return staged
