"""Ed25519 keys for signing packs (cryptography), and the vehicle's trust store.

A key id is the first 16 hex digits of the SHA-256 of the raw public key; manifests name their issuer
by it. Private keys are PKCS#8 PEM files with mode 0600; public keys, and the trust store's entries,
are SubjectPublicKeyInfo PEM files named `<key id>.pub`.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from .. import durable
from ..errors import BadInput, InputMissing, OutputError, require_file, unreadable

log = logging.getLogger("edge_omen.packs")


def key_id(public: Ed25519PublicKey) -> str:
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


@dataclass(frozen=True)
class KeyPair:
    key_id: str
    private_path: Path
    public_path: Path


def generate(out_dir: str | os.PathLike[str]) -> KeyPair:
    """Write a new key pair into `out_dir` (the private key readable by its owner only)."""
    out = durable.make_dirs(out_dir)
    private = Ed25519PrivateKey.generate()
    kid = key_id(private.public_key())
    priv_path, pub_path = out / f"{kid}.key", out / f"{kid}.pub"
    if priv_path.exists():
        raise OutputError(f"{priv_path} already exists")
    durable.atomic_write(priv_path, private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                          serialization.NoEncryption()), mode=0o600)
    os.chmod(priv_path, 0o600)  # atomic_write's mode is filtered by the umask; be sure
    durable.atomic_write(pub_path, private.public_key().public_bytes(serialization.Encoding.PEM,
                                                                     serialization.PublicFormat.SubjectPublicKeyInfo))
    return KeyPair(kid, priv_path, pub_path)


def load_private(path: str | os.PathLike[str]) -> Ed25519PrivateKey:
    path = Path(path)
    require_file(path, "signing key")
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (ValueError, TypeError) as e:
        first = str(e).split(". ")[0]  # cryptography appends a link to its FAQ and an error code
        raise BadInput(f"{path} is not an unencrypted PEM private key: {first}",
                       "use the .key that `edge-omen keygen` wrote") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise BadInput(f"{path} is not an Ed25519 key", "make one with `edge-omen keygen`")
    if path.stat().st_mode & 0o077:
        raise BadInput(f"signing key {path} is readable by others", f"chmod 600 {path}")
    return key


def load_public(path: str | os.PathLike[str]) -> Ed25519PublicKey:
    path = Path(path)
    try:
        key = serialization.load_pem_public_key(path.read_bytes())
    except OSError as e:
        raise BadInput(f"{path} cannot be read: {e.strerror}", "a trusted key is a .pub file that "
                       "`edge-omen keygen` wrote") from None
    except (ValueError, TypeError) as e:
        first = str(e).split(". ")[0]  # cryptography appends a link to its FAQ
        raise BadInput(f"{path} is not a PEM public key: {first}", "copy the .pub that `edge-omen keygen` wrote") from None
    if not isinstance(key, Ed25519PublicKey):
        raise BadInput(f"{path} is not an Ed25519 public key")
    return key


class TrustStore:
    """The public keys a vehicle accepts packs from: every `*.pub` in a directory.

    A file that is not a readable Ed25519 key trusts no one: it is skipped with a warning (and listed in
    `unreadable`), so one damaged entry does not stop packs signed by the other keys."""

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.dir = Path(directory)
        if self.dir.exists() and not self.dir.is_dir():
            raise BadInput(f"trust store {self.dir} is a file, not a folder", "point it at the folder of the "
                           "fleet's public keys (*.pub)")
        if not self.dir.is_dir():
            raise InputMissing(self.dir, "trust store", "create it and add the fleet's public keys (*.pub)")
        try:  # not glob: it takes a folder it may not list for an empty one, and every pack for unsigned
            names = sorted(n for n in os.listdir(self.dir) if n.endswith(".pub"))
        except OSError as e:
            raise unreadable(e, self.dir, "trust store") from None
        self.keys: dict[str, Ed25519PublicKey] = {}
        self.unreadable: dict[Path, str] = {}
        for p in (self.dir / n for n in names):
            try:
                key = load_public(p)
            except BadInput as e:
                self.unreadable[p] = str(e)
                log.warning("event=trust_key_unreadable path=%s error=%s", p, e)
                continue
            self.keys[key_id(key)] = key

    def verify(self, issuer: str, data: bytes, signature: bytes) -> bool | None:
        """True: valid; False: invalid signature; None: the issuer is not trusted."""
        key = self.keys.get(issuer)
        if key is None:
            return None
        try:
            key.verify(signature, data)
        except InvalidSignature:
            return False
        return True
