"""The pack manifest: what a pack claims to be and holds, signed by its issuer.

Contract: storage/pack.md and storage/pack-manifest.schema.json. Parsing is strict (unknown keys,
wrong types and unsafe paths are refusals), because a manifest arrives over untrusted links.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from ..errors import VerificationError

FORMAT = "edge_omen.pack"
FORMAT_VERSION = "1.0"
MODEL_FAMILY = "edge-omen-sparsedrive-compact"
MANIFEST_NAME = "manifest.json"
SIGNATURE_NAME = "manifest.sig"
PAYLOAD_DIR = "payload/"

Kind = Literal["base", "class", "labels"]
ROLES = ("model", "segmenter", "train", "replay", "validation", "masks", "labels")
ROLES_BY_KIND: dict[str, tuple[str, ...]] = {
    "base": ("model", "segmenter", "replay", "validation"),
    "class": ("train", "validation", "masks", "segmenter"),
    "labels": ("labels",),
}
TRAINING_BOUNDS: dict[str, tuple[float, float]] = {  # what a pack may ask of the vehicle's trainer
    "epochs_stage1": (1, 50), "epochs_stage2": (1, 20), "lr_scale": (0.1, 2.0),
}
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
_SAFE_PATH = re.compile(r"^payload/([A-Za-z0-9][A-Za-z0-9_.-]{0,127}/)*[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
INT_MAX = 2**63 - 1  # the catalog keeps versions and times as SQLite INTEGERs (signed 64-bit)


class PackRejected(VerificationError):
    """A pack refused, with a short machine-readable `code` (listed in storage/pack.md)."""

    def __init__(self, code: str, message: str, hint: str | None = None) -> None:
        super().__init__(f"pack rejected ({code}): {message}", hint)
        self.code = code
        self.reason = message


@dataclass(frozen=True)
class NewClass:
    name: str
    av2: str  # the av2 category it is evaluated as
    nuscenes: tuple[str, ...] = ()  # nuScenes categories it covers


@dataclass(frozen=True)
class FileEntry:
    path: str  # payload/...
    bytes: int
    sha256: str
    role: str
    sequence_sha256: str | None = None  # labels and masks: the vehicle's sequence they belong to


@dataclass(frozen=True)
class Manifest:
    kind: Kind
    pack_id: str
    issuer: str  # key id
    version: int  # per issuer, only goes up
    created_ns: int
    expires_ns: int
    classes: tuple[str, ...]  # the vehicle's exact ordered classes this pack is for (base: the model's)
    new_classes: tuple[NewClass, ...] = ()
    files: tuple[FileEntry, ...] = ()
    training: dict[str, float] = field(default_factory=dict)
    model_family: str = MODEL_FAMILY
    format: str = FORMAT
    format_version: str = FORMAT_VERSION

    def to_json(self) -> bytes:
        d = asdict(self)
        return (json.dumps(d, indent=2, sort_keys=True) + "\n").encode()

    def files_with(self, role: str) -> list[FileEntry]:
        return [f for f in self.files if f.role == role]

    @property
    def all_classes(self) -> tuple[str, ...]:
        """The vehicle's classes after this pack: the old ones, then the new ones in order."""
        return self.classes + tuple(c.name for c in self.new_classes if c.name not in self.classes)


def parse(data: bytes) -> Manifest:
    """Bytes -> Manifest, or PackRejected('malformed_manifest') naming the field."""
    try:
        d = json.loads(data)
    except (ValueError, UnicodeDecodeError) as e:
        raise PackRejected("malformed_manifest", f"manifest is not JSON: {e}") from None
    if not isinstance(d, dict):
        raise PackRejected("malformed_manifest", "manifest is not a JSON object")
    if d.get("format") != FORMAT:
        raise PackRejected("not_a_pack", f"manifest format is {d.get('format')!r}, not {FORMAT!r}")
    if str(d.get("format_version", "")).split(".")[0] != FORMAT_VERSION.split(".")[0]:
        raise PackRejected("unsupported_version", f"pack format version {d.get('format_version')!r} is not supported "
                           f"(this build reads {FORMAT_VERSION.split('.')[0]}.x)", "upgrade edge-omen")
    known = {"kind", "pack_id", "issuer", "version", "created_ns", "expires_ns", "classes", "new_classes", "files",
             "training", "model_family", "format", "format_version"}
    _no_extra(d, known, "manifest")
    try:
        m = Manifest(
            kind=_choice(d, "kind", tuple(ROLES_BY_KIND)), pack_id=_name(d, "pack_id"), issuer=_str(d, "issuer"),
            version=_int(d, "version", 1, INT_MAX), created_ns=_int(d, "created_ns", 0, INT_MAX),
            expires_ns=_int(d, "expires_ns", 0, INT_MAX),
            classes=tuple(_name_list(d, "classes")), new_classes=tuple(_new_class(c, i) for i, c in
                                                                      enumerate(_list(d, "new_classes", []))),
            files=tuple(_file(f, i) for i, f in enumerate(_list(d, "files"))),
            training=_training(d.get("training", {})), model_family=_str(d, "model_family"),
            format=d["format"], format_version=str(d["format_version"]),
        )
    except KeyError as e:
        raise PackRejected("malformed_manifest", f"manifest lacks {e.args[0]!r}") from None
    paths = [f.path for f in m.files]
    if len(set(paths)) != len(paths):
        raise PackRejected("malformed_manifest", "a payload path is listed twice")
    for f in m.files:
        if f.role not in ROLES_BY_KIND[m.kind]:
            raise PackRejected("malformed_manifest", f"{f.path}: role {f.role!r} does not belong in a {m.kind} pack",
                               f"{m.kind} packs hold: {', '.join(ROLES_BY_KIND[m.kind])}")
    if m.expires_ns <= m.created_ns:
        raise PackRejected("malformed_manifest", "expires_ns is not after created_ns")
    return m


def _no_extra(d: dict[str, Any], known: set[str], where: str) -> None:
    extra = sorted(set(d) - known)
    if extra:
        raise PackRejected("malformed_manifest", f"{where} has unknown keys: {', '.join(extra)}")


def _str(d: dict[str, Any], key: str) -> str:
    v = d[key]
    if not isinstance(v, str) or not v:
        raise PackRejected("malformed_manifest", f"{key} must be a non-empty string, got {v!r}")
    return v


def _name(d: dict[str, Any], key: str) -> str:
    v = _str(d, key)
    if not _SAFE_NAME.match(v):
        raise PackRejected("malformed_manifest", f"{key} {v!r} is not a safe name (letters, digits, '-', '_', '.')")
    return v


def _int(d: dict[str, Any], key: str, lo: int, hi: int | None = None) -> int:
    v = d[key]
    if not isinstance(v, int) or isinstance(v, bool) or v < lo or (hi is not None and v > hi):
        bounds = f">= {lo}" if hi is None else f"in {lo}..{hi}"
        shown = repr(v)
        raise PackRejected("malformed_manifest", f"{key} must be an integer {bounds}, got "
                           f"{shown[:40]}{'...' if len(shown) > 40 else ''}")
    return v


def _choice(d: dict[str, Any], key: str, choices: tuple[str, ...]) -> str:
    v = d[key]
    if v not in choices:
        raise PackRejected("malformed_manifest", f"{key} {v!r} is not one of {', '.join(choices)}")
    return v


def _list(d: dict[str, Any], key: str, default: list[Any] | None = None) -> list[Any]:
    v = d.get(key, default) if default is not None else d[key]
    if not isinstance(v, list):
        raise PackRejected("malformed_manifest", f"{key} must be a list")
    return v


def _name_list(d: dict[str, Any], key: str) -> list[str]:
    v = _list(d, key)
    for x in v:
        if not isinstance(x, str) or not _SAFE_NAME.match(x):
            raise PackRejected("malformed_manifest", f"{key} holds {x!r}, not a class name")
    if len(set(v)) != len(v):
        raise PackRejected("malformed_manifest", f"{key} lists a class twice")
    return v


def _new_class(c: Any, i: int) -> NewClass:
    if not isinstance(c, dict):
        raise PackRejected("malformed_manifest", f"new_classes[{i}] is not an object")
    _no_extra(c, {"name", "av2", "nuscenes"}, f"new_classes[{i}]")
    nus = c.get("nuscenes", [])
    if not isinstance(nus, list) or not all(isinstance(x, str) for x in nus):
        raise PackRejected("malformed_manifest", f"new_classes[{i}].nuscenes must be a list of strings")
    return NewClass(name=_name(c, "name"), av2=_str(c, "av2"), nuscenes=tuple(nus))


def _file(f: Any, i: int) -> FileEntry:
    if not isinstance(f, dict):
        raise PackRejected("malformed_manifest", f"files[{i}] is not an object")
    _no_extra(f, {"path", "bytes", "sha256", "role", "sequence_sha256"}, f"files[{i}]")
    path = _str(f, "path")
    if not _SAFE_PATH.match(path) or "/../" in path or path.endswith("/.."):
        raise PackRejected("unsafe_path", f"files[{i}].path {path!r} is not a plain path under payload/")
    sha = _str(f, "sha256")
    seq = f.get("sequence_sha256")
    if not _HEX64.match(sha) or (seq is not None and (not isinstance(seq, str) or not _HEX64.match(seq))):
        raise PackRejected("malformed_manifest", f"files[{i}] has a malformed SHA-256")
    return FileEntry(path=path, bytes=_int(f, "bytes", 0), sha256=sha, role=_choice(f, "role", ROLES),
                     sequence_sha256=seq)


def _training(t: Any) -> dict[str, float]:
    if not isinstance(t, dict):
        raise PackRejected("malformed_manifest", "training must be an object")
    _no_extra(t, set(TRAINING_BOUNDS), "training")
    out = {}
    for k, v in t.items():
        lo, hi = TRAINING_BOUNDS[k]
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not lo <= v <= hi:
            raise PackRejected("malformed_manifest", f"training.{k} = {v!r} is outside [{lo}, {hi}]")
        out[k] = v
    return out
