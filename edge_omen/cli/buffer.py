"""`edge-omen buffer`: the replay buffer — which sequences, why they were chosen, what they hold."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from .. import durable
from ..config import load_config
from ..errors import InputMissing
from .output import add_json_flag, emit, human_bytes, table

NAME = "buffer"
AUDIENCE = "engineer"
HELP = "the replay buffer: ls, show SEQ, export SEQ --out DIR (contact sheet and bird's-eye view)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="buffer_command", required=True, metavar="SUBCOMMAND")
    ls = s.add_parser("ls", help="the buffered sequences: the class and score each was chosen for, size, boxes")
    ls.set_defaults(func=cmd_ls)
    show = s.add_parser("show", help="one buffered sequence: its path, the step that chose it, its label sets")
    show.add_argument("sequence")
    show.set_defaults(func=cmd_show)
    ex = s.add_parser("export", help="the sequence file, a contact sheet of its cameras and a bird's-eye view")
    ex.add_argument("sequence")
    ex.add_argument("--out", type=Path, required=True)
    ex.set_defaults(func=cmd_export)
    for sp in (ls, show, ex):
        add_json_flag(sp)


def _choices(store: Any) -> dict[str, dict[str, Any]]:
    """Per buffered sequence, the class and score it was chosen for, from the step that chose it."""
    out: dict[str, dict[str, Any]] = {}
    for (job_id, model, result) in store.catalog.db.execute(
            "SELECT id, model, result FROM jobs WHERE state = 'done' ORDER BY id"):
        for e in (json.loads(result or "{}").get("step", {}).get("buffer") or []):
            seq = str(e.get("sequence_id") or Path(str(e.get("sequence", ""))).stem)
            out[seq] = {"class": e.get("cls") or e.get("class"), "score": e.get("score"), "job": job_id,
                        "model": model}
    return out


def _entries(args: argparse.Namespace) -> list[dict[str, Any]]:
    from ..store.store import Store

    cfg = load_config(args.config, overrides=args.overrides)
    with Store.from_config(cfg, read_only=True) as store:
        chosen = _choices(store)
        rows = []
        for seq_id in sorted({p.sequence_id for p in store.catalog.pins(reason="replay")}):
            r = store.get(seq_id)
            refs = [p.ref for p in store.catalog.pins(seq_id, "replay")]
            c = chosen.get(seq_id, {})
            rows.append({"sequence": seq_id, "path": str(store.path_of(r)), "class": c.get("class"),
                         "score": c.get("score"), "chosen_by": c.get("model") or ",".join(refs),
                         "bytes": r.bytes, "keyframes": r.keyframes, "annotated": r.classes,
                         "label_sets": [ls.file for ls in store.label_sets(seq_id)]})
    return rows


def cmd_ls(args: argparse.Namespace) -> int:
    rows = _entries(args)
    emit(args, rows, lambda rs: table([[r["sequence"], r["class"] or "-",
                                        "-" if r["score"] is None else f"{r['score']:.3g}", r["chosen_by"],
                                        r["keyframes"], human_bytes(r["bytes"]),
                                        ",".join(f"{k}:{v}" for k, v in r["annotated"].items()) or "-"] for r in rs],
                                      ["sequence", "class", "score", "chosen by", "keyframes", "size", "boxes"])
         if rs else "(the replay buffer is empty)")
    return 0


def _one(args: argparse.Namespace) -> dict[str, Any]:
    for r in _entries(args):
        if r["sequence"] == args.sequence:
            return r
    raise InputMissing(args.sequence, "sequence in the replay buffer", "see `edge-omen buffer ls`")


def cmd_show(args: argparse.Namespace) -> int:
    from ..sim.mix import dataset_mix

    r = _one(args)
    mix = dataset_mix([r["path"]], horizons=(12,)).to_dict()
    r |= {"objects": mix["classes"], "motion_profiles_12_steps": mix["profiles_12_steps"]}
    emit(args, r, lambda d: "\n".join(
        [f"{k}: {v}" for k, v in d.items() if k not in ("objects", "motion_profiles_12_steps")]
        + ["objects: " + ", ".join(f"{c} {v['boxes']} boxes / {v['tracks']} tracks" for c, v in d["objects"].items())]
        + [f"motion ({c}): static {p['static']:.0%}, linear {p['linear']:.0%}, non-linear {p['non-linear']:.0%}"
           for c, p in d["motion_profiles_12_steps"].items()]))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from ..sequence.reader import SequenceReader
    from ..viz.preview import write_preview

    r = _one(args)
    durable.make_dirs(args.out)
    dst = args.out / Path(r["path"]).name
    durable.atomic_copy(r["path"], dst)
    n = sum(1 for _ in SequenceReader(dst).keyframes(with_images=False, with_gt=False))
    png = write_preview(dst, args.out / f"{r['sequence']}.png", n // 2)
    emit(args, {"sequence": str(dst), "picture": str(png)}, lambda d: f"wrote {d['sequence']} and {d['picture']}")
    return 0
