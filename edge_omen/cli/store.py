"""`edge-omen store`: inspect and maintain the bounded sequence store."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from ..config import load_config
from ..store.catalog import PIN_REASONS, SequenceRow
from ..store.reconcile import reconcile
from ..store.retention import enforce
from ..store.store import Store
from ..store.verify import verify
from .arguments import number
from .output import add_json_flag, emit, human_bytes, table

NAME = "store"
AUDIENCE = "engineer"
HELP = "inspect and maintain the bounded sequence store"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    p.add_argument("--root", type=Path, help="store directory (default: store.root from the configuration)")
    s = p.add_subparsers(dest="store_command", required=True, metavar="SUBCOMMAND")

    ls = s.add_parser("ls", help="list sequences, oldest first")
    ls.add_argument("--source", choices=("sim", "drive", "pack", "import"))
    ls.add_argument("--class", dest="cls", metavar="CLASS", help="only sequences with annotations of CLASS")
    ls.add_argument("--pinned", action="store_true", help="only pinned sequences")
    ls.add_argument("--limit", type=number(int, least=0), default=None)
    ls.set_defaults(func=cmd_ls)
    du = s.add_parser("du", help="bytes used, pinned, quota and free space; alarms")
    du.set_defaults(func=cmd_du)
    show = s.add_parser("show", help="one sequence: catalog row, pins, label sets")
    show.add_argument("sequence")
    show.set_defaults(func=cmd_show)
    ver = s.add_parser("verify", help="check every sequence file's size, hash and chunk CRCs, and that its label sets read as valid")
    ver.add_argument("sequences", nargs="*")
    ver.set_defaults(func=cmd_verify)
    gc = s.add_parser("gc", help="run a retention pass now (evict the oldest unpinned sequences if over bounds)")
    gc.set_defaults(func=cmd_gc)
    rec = s.add_parser("recover", help="reconcile catalog and files (what start-up does after a crash)")
    rec.set_defaults(func=cmd_recover)
    pin = s.add_parser("pin", help="protect a sequence from eviction")
    pin.add_argument("sequence")
    pin.add_argument("--reason", choices=PIN_REASONS, default="operator")
    pin.add_argument("--ref", default="", help="which buffer, pack or job holds the pin")
    pin.set_defaults(func=cmd_pin)
    unpin = s.add_parser("unpin", help="remove pins from a sequence")
    unpin.add_argument("sequence")
    unpin.add_argument("--reason", choices=PIN_REASONS, help="only pins with this reason (default: all)")
    unpin.add_argument("--ref", help="only pins with this reference")
    unpin.set_defaults(func=cmd_unpin)
    for sp in (ls, du, show, ver, gc, rec, pin, unpin):
        add_json_flag(sp)


def open_store(args: argparse.Namespace, must_exist: bool = True, **kw: object) -> Store:
    cfg = load_config(args.config, overrides=args.overrides)
    return Store.from_config(cfg, root=args.root, must_exist=must_exist, **kw)


def _row(r: SequenceRow, pins: list[str]) -> dict[str, Any]:
    return dataclasses.asdict(r) | {"pins": pins}


def cmd_ls(args: argparse.Namespace) -> int:
    with open_store(args, read_only=True) as store:
        where, params = ["state != 'deleting'"], []
        if args.source:
            where.append("source = ?")
            params.append(args.source)
        if args.pinned:
            where.append("id IN (SELECT sequence_id FROM pins)")
        if args.cls:
            where.append("EXISTS (SELECT 1 FROM json_each(sequences.classes) WHERE key = ?)")
            params.append(args.cls)
        rows = store.catalog.sequences(" AND ".join(where), tuple(params), limit=args.limit)
        pins: dict[str, list[str]] = {}
        for p in store.catalog.pins():
            pins.setdefault(p.sequence_id, []).append(f"{p.reason}:{p.ref}" if p.ref else p.reason)
        result = [_row(r, pins.get(r.id, [])) for r in rows]
    emit(args, result, _ls_text)
    return 0


def _ls_text(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "(no sequences)"
    return table([[r["id"], r["source"], r["keyframes"], human_bytes(r["bytes"]),
                   ",".join(sorted(r["classes"])) or "-", r["integrity"], ",".join(r["pins"]) or "-"] for r in rows],
                 ["sequence", "source", "keyframes", "size", "classes", "integrity", "pins"])


def cmd_du(args: argparse.Namespace) -> int:
    with open_store(args, read_only=True) as store:
        u = store.usage()
        by_source = {r[0]: {"sequences": r[1], "bytes": r[2]} for r in store.catalog.db.execute(
            "SELECT source, COUNT(*), SUM(bytes) FROM sequences GROUP BY source ORDER BY source")}
    result = dataclasses.asdict(u) | {"by_source": by_source, "root": str(store.root)}
    emit(args, result, lambda d: "\n".join([
        f"{d['root']}: {human_bytes(d['held_bytes'])} of {human_bytes(d['quota_bytes'])} quota "
        f"({human_bytes(d['pinned_bytes'])} pinned); {human_bytes(d['free_bytes'])} free on the filesystem",
        f"  {d['sequences']} sequences {human_bytes(d['bytes'])}, label sets {human_bytes(d['label_bytes'])}, "
        f"pack files {human_bytes(d['pack_bytes'])}, quarantine/ {human_bytes(d['quarantine_bytes'])}; "
        f"outside the quota: catalog and reserve {human_bytes(d['bookkeeping_bytes'])}",
        *(f"  {k}: {v['sequences']} sequences, {human_bytes(v['bytes'])}" for k, v in d["by_source"].items()),
        *(f"  ALARM {k}: {v}" for k, v in d["alarms"].items())]))
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    with open_store(args, read_only=True) as store:
        row = store.get(args.sequence)
        pins = [dataclasses.asdict(p) for p in store.catalog.pins(row.id)]
        labels = [dataclasses.asdict(ls) for ls in store.label_sets(row.id)]
    result = dataclasses.asdict(row) | {"path": str(store.path_of(row)), "pins": pins, "label_sets": labels}
    emit(args, result, lambda d: "\n".join(
        [f"{k}: {', '.join(v) if isinstance(v, (list, tuple)) else v}" for k, v in d.items()
         if k not in ("pins", "label_sets")]
        + [f"pin: {p['reason']} {p['ref']}".rstrip() for p in d["pins"]]
        + [f"label set: {ls['name']} v{ls['version']} ({ls['boxes']} boxes, {', '.join(ls['classes'])})"
           for ls in d["label_sets"]]))
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from ..store import mirror
    from ..store.catalog import RECOVER_HINT, damage

    with open_store(args) as store:
        catalog = damage(store.catalog.path)  # pages the commands never read are checked too
        verdicts = verify(store, args.sequences or None)
        stale = mirror.disagreement(store.catalog)
    result = {"checked": sum(v.label_set is None for v in verdicts),
              "label_sets_checked": sum(v.label_set is not None for v in verdicts),
              "bad": [dataclasses.asdict(v) for v in verdicts if not v.ok],
              "catalog": "ok" if catalog is None else f"{catalog}: {RECOVER_HINT}",
              "mirror": stale or "agrees with the catalog"}
    emit(args, result, lambda d: "\n".join(
        [f"checked {d['checked']} sequences and {d['label_sets_checked']} label sets, {len(d['bad'])} bad"]
        + [f"  {b['sequence_id']}{' label set ' + b['label_set'] if b['label_set'] else ''}: {b['problem']}"
           for b in d["bad"]] + [f"catalog: {d['catalog']}", f"mirror: {d['mirror']}"]))
    return 0 if not result["bad"] and catalog is None and stale is None else 65


def cmd_gc(args: argparse.Namespace) -> int:
    with open_store(args) as store:
        rep = enforce(store)
    result = dataclasses.asdict(rep) | {"used_after": rep.used_after}
    emit(args, result, lambda d: f"evicted {len(d['evicted'])} sequences"
         + (f" and {len(d['quarantine_dropped'])} quarantined files" if d["quarantine_dropped"] else "")
         + f", freed {human_bytes(d['freed_bytes'])}" + (f"\nALARM: {d['alarm']}" if d["alarm"] else ""))
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    # rebuild_damaged_catalog takes the recording lock: a running recorder's open sequence is not a torn one
    with open_store(args, must_exist=False, rebuild_damaged_catalog=True) as store:
        console = Console(stderr=True)
        columns = (TextColumn("store recover"), BarColumn(), MofNCompleteColumn(), TextColumn("files read"),
                   TimeRemainingColumn())
        with Progress(*columns, console=console, transient=True, disable=not console.is_terminal) as bar:
            task = bar.add_task("adopt", total=None)
            rep = reconcile(store, on_adopt=lambda done, total: bar.update(task, completed=done, total=total))
    result = dataclasses.asdict(rep)
    emit(args, result, lambda d: "\n".join(f"{k}: {v}" for k, v in d.items() if v) or "catalog and files agree")
    return 0


def cmd_pin(args: argparse.Namespace) -> int:
    with open_store(args) as store:
        store.pin(args.sequence, args.reason, args.ref)
        pins = [dataclasses.asdict(p) for p in store.catalog.pins(args.sequence)]
    emit(args, {"sequence": args.sequence, "pins": pins},
         lambda d: f"{d['sequence']} pinned: " + ", ".join(p["reason"] for p in d["pins"]))
    return 0


def cmd_unpin(args: argparse.Namespace) -> int:
    with open_store(args) as store:
        n = store.unpin(args.sequence, args.reason, args.ref)
    emit(args, {"sequence": args.sequence, "removed": n}, lambda d: f"removed {d['removed']} pins from {d['sequence']}")
    return 0
