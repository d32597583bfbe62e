"""`edge-omen pack`: build, sign, verify, push and ingest label packs."""

from __future__ import annotations

import argparse
import dataclasses
import re
import tempfile
import time
from pathlib import Path

from ..config import load_config
from ..errors import UsageError
from ..metrics.classes import PROJECT_TO_AV2
from ..packs.build import PayloadFile, build_pack, push
from ..packs.content import check_content
from ..packs.ingest import process, recover_interrupted
from ..packs.keys import TrustStore
from ..packs.manifest import INT_MAX, NewClass
from ..packs.quarantine import Quarantine
from ..packs.verify import Limits, verify_pack
from ..sequence.reader import SequenceReader
from .arguments import class_list, number
from .output import add_json_flag, emit

NAME = "pack"
AUDIENCE = "operator"
HELP = "label packs: build and sign (fleet), verify, push, ingest (vehicle)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="pack_command", required=True, metavar="SUBCOMMAND")
    b = s.add_parser("build", help="build and sign a pack")
    b.add_argument("--kind", choices=("base", "class", "labels"), required=True)
    b.add_argument("--key", type=Path, required=True, help="private signing key (from `edge-omen keygen`)")
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--id", dest="pack_id", required=True, help="pack id (letters, digits, '-', '_', '.')")
    b.add_argument("--version", type=_version, required=True, help="per-issuer version; must exceed the last accepted")
    b.add_argument("--classes", required=True, type=class_list, help="the vehicle's classes, in order (base: the model's)")
    b.add_argument("--new-class", dest="new_classes", action="append", default=[], metavar="NAME[=AV2]",
                   help="a class this pack adds (repeatable); its av2 category defaults to the project map")
    b.add_argument("--model", type=Path, help="base: the model checkpoint")
    b.add_argument("--segmenter", type=Path, help="base or class: a segmenter ONNX file")
    for role, what in (("train", "class: sequences labelled for the new classes"),
                       ("replay", "base: the initial replay buffer"),
                       ("validation", "held-out validation sequences")):
        b.add_argument(f"--{role}", nargs="+", type=Path, default=[], metavar="FILE_OR_DIR", help=what)
    b.add_argument("--labels", nargs="+", type=_labels_item, default=[], metavar="SEQ_SHA256=FILE",
                   help="labels: label-set files for sequences the vehicle has, by content hash")
    b.add_argument("--valid-days", type=number(above=0.0, most=36500.0), default=30.0)
    b.add_argument("--epochs-stage1", type=number(int, least=0))
    b.add_argument("--epochs-stage2", type=number(int, least=0))
    b.add_argument("--no-compress", action="store_true", help="plain tar instead of tar.zst")
    b.set_defaults(func=cmd_build)
    v = s.add_parser("verify", help="check a pack's signature, hashes, members and contents against a trust store, as a vehicle would")
    v.add_argument("pack", type=Path)
    v.add_argument("--trust", type=Path, help="directory of trusted *.pub keys (default: packs.trust_dir)")
    v.set_defaults(func=cmd_verify)
    pu = s.add_parser("push", help="put a pack into a vehicle's inbox (temporary name, fsync, rename)")
    pu.add_argument("pack", type=Path)
    pu.add_argument("--inbox", type=Path, required=True)
    pu.set_defaults(func=cmd_push)
    ing = s.add_parser("ingest", help="copy a pack into the inbox and take it in now, as the daemon would")
    ing.add_argument("pack", type=Path)
    ing.add_argument("--root", type=Path, help="store directory (default: store.root)")
    ing.set_defaults(func=cmd_ingest)
    for sp in (b, v, pu, ing):
        add_json_flag(sp)


def _version(text: str) -> int:
    """1..2**63-1: the vehicle's catalog keeps it as a signed 64-bit integer."""
    v = number(int, least=1)(text)
    if v > INT_MAX:
        raise argparse.ArgumentTypeError(f"must be at most {INT_MAX}, not {text}")
    return v


def _labels_item(text: str) -> tuple[str, Path]:
    """`SEQ_SHA256=FILE` -> (hash, file), refused as usage here: without the `=` the file would be `.`."""
    sha, eq, path = text.partition("=")
    if not eq or not path:
        raise argparse.ArgumentTypeError(f"{text!r} is not SEQ_SHA256=FILE (the SHA-256 of a sequence the "
                                         "vehicle has, '=', then its label-set file)")
    if not re.fullmatch(r"[0-9a-fA-F]{64}", sha):
        raise argparse.ArgumentTypeError(f"{text!r}: {sha!r} is not a SHA-256 (64 hex digits) in SEQ_SHA256=FILE")
    return sha.lower(), Path(path)


def _sequences(items: list[Path], flag: str) -> list[Path]:
    """Each item a sequence file, or a folder of them: a folder without one is a mistake, not an empty set."""
    out: list[Path] = []
    for it in items:
        found = sorted(it.glob("*.mcap")) if it.is_dir() else [it]
        if not found:
            raise UsageError(f"--{flag} {it}: the folder holds no .mcap sequence file", "name the folder of sequences")
        out += found
    return out


def cmd_build(args: argparse.Namespace) -> int:
    files = [PayloadFile(args.model, "model")] if args.model else []
    if args.segmenter:
        files.append(PayloadFile(args.segmenter, "segmenter"))
    for role in ("train", "replay", "validation"):
        files += [PayloadFile(p, role) for p in _sequences(getattr(args, role), role)]
    for sha, path in args.labels:
        files.append(PayloadFile(path, "labels", sequence_sha256=sha))
    new = []
    for spec in args.new_classes:
        name, _, av2 = spec.partition("=")
        new.append(NewClass(name, av2 or PROJECT_TO_AV2.get(name, name.upper())))
    training = {k: v for k, v in (("epochs_stage1", args.epochs_stage1), ("epochs_stage2", args.epochs_stage2))
                if v is not None}
    m = build_pack(args.out, kind=args.kind, pack_id=args.pack_id, version=args.version, key=args.key,
                   classes=args.classes, files=files, new_classes=tuple(new),
                   training=training, valid_days=args.valid_days, compress=not args.no_compress)
    result = {"pack": str(args.out), "bytes": args.out.stat().st_size, **dataclasses.asdict(m)}
    emit(args, result, lambda d: f"built {d['pack']} ({d['kind']} pack {d['pack_id']} v{d['version']}, "
         f"{len(d['files'])} files, {d['bytes']} bytes, signed by {d['issuer']})")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, overrides=args.overrides)
    trust = TrustStore((args.trust or cfg.packs.trust_dir).expanduser())
    with tempfile.TemporaryDirectory() as staging:
        vp = verify_pack(args.pack, trust, Path(staging), now_ns=time.time_ns(), limits=Limits.from_config(cfg.packs))
        check_content(vp.manifest, vp.staged)
        sequences = {p: SequenceReader(f).meta.sequence_id for p, f in vp.staged.items() if p.endswith(".mcap")}
    m = vp.manifest
    result = {"ok": True, "file_sha256": vp.file_sha256, **dataclasses.asdict(m), "sequence_ids": sequences}
    emit(args, result, lambda d: f"{args.pack}: OK — {d['kind']} pack {d['pack_id']} v{d['version']} from "
         f"{d['issuer']}, for classes {d['classes']}, {len(d['files'])} files verified, contents checked")
    return 0


def cmd_push(args: argparse.Namespace) -> int:
    dst = push(args.pack, args.inbox)
    emit(args, {"pushed": str(dst)}, lambda d: f"pushed {d['pushed']}")
    return 0


def cmd_ingest(args: argparse.Namespace) -> int:
    from .store import open_store

    cfg = load_config(args.config, overrides=args.overrides)
    trust = TrustStore(cfg.packs.trust_dir.expanduser())
    with open_store(args, must_exist=False) as store:
        recover_interrupted(store)
        queued = push(args.pack, cfg.packs.inbox.expanduser())  # the original stays where it is
        acc = process(queued, store, trust, Quarantine.from_config(cfg.packs), limits=Limits.from_config(cfg.packs))
    emit(args, dataclasses.asdict(acc), lambda d: f"accepted {d['kind']} pack {d['pack_id']} v{d['version']}: "
         f"{len(d['sequences'])} sequences, {len(d['label_sets'])} label sets; vehicle classes {d['classes']}")
    return 0
