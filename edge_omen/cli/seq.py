"""`edge-omen seq`: inspect and repair sequence files."""

from __future__ import annotations

import argparse
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..sequence.info import sequence_info
from ..sequence.recover import recover
from .output import add_json_flag, emit, human_bytes, table

NAME = "seq"
AUDIENCE = "engineer"
HELP = "inspect and repair sequence files (MCAP)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="seq_command", required=True, metavar="SUBCOMMAND")
    info = s.add_parser("info", help="topics, counts, duration, cameras, classes, size")
    info.add_argument("file", type=Path)
    add_json_flag(info)
    info.set_defaults(func=cmd_info)
    rec = s.add_parser("recover", help="rewrite a torn file as a complete, indexed one")
    rec.add_argument("file", type=Path)
    rec.add_argument("--out", type=Path, help="output file (default: NAME.mcap for NAME.mcap.part, "
                                             "else NAME.recovered.mcap)")
    rec.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    add_json_flag(rec)
    rec.set_defaults(func=cmd_recover)


def cmd_info(args: argparse.Namespace) -> int:
    emit(args, sequence_info(args.file), _info_text)
    return 0


def _info_text(i: dict[str, Any]) -> str:
    lines = [
        f"{i['path']}: sequence {i['sequence_id']} ({i['source']}), format {i['format_version']}, "
        f"{human_bytes(i['bytes'])}" + ("" if i["complete"] else f", TORN: {i['torn']['problem']}"),
        f"  {i['keyframes']} keyframes at {i['keyframe_hz']:g} Hz over {i['duration_s']:.1f} s; "
        f"cameras: {', '.join(i['cameras'])}",
        f"  annotated classes: {', '.join(i['annotated_classes']) or '(none)'}"
        + (f"; sim {i['sim_version']}" if i["sim_version"] else ""),
    ]
    if i["classes"]:
        lines.append("  " + ", ".join(f"{k}: {v['boxes']} boxes / {v['tracks']} tracks"
                                      for k, v in i["classes"].items()))
    rows = [[t, v["schema"], v["messages"]] for t, v in i["topics"].items()]
    lines.append(table(rows, ["topic", "schema", "messages"]) if rows else
                 "  no message could be read (`edge-omen seq recover` says what can be salvaged)")
    return "\n".join(lines)


def cmd_recover(args: argparse.Namespace) -> int:
    report = recover(args.file, args.out, overwrite=args.overwrite)
    result = asdict(report) | {"lost_anything": report.lost_anything}
    emit(args, result, _recover_text)
    return 0


def _recover_text(r: dict[str, Any]) -> str:
    if r["was_complete"] and not r["lost_anything"]:
        return f"{r['source']} was complete; rewrote {r['messages']} messages to {r['output']}"
    lines = [f"recovered {r['messages']} messages ({r['keyframes']} keyframes) into {r['output']}"]
    if r["length_corrupt"]:
        lines.append(f"  the last {human_bytes(r['bytes_lost'])} could not be read, though the file was not cut "
                     f"off: {r['tail_problem']}")
    elif not r["was_complete"] and not r["data_end_seen"]:
        lines.append(f"  the file ends without its summary: anything written after the last "
                     f"{human_bytes(r['bytes_lost'])} (unreadable) is unknown; {r['tail_problem']}")
    for c in r["lost_chunks"]:
        lines.append(f"  skipped a corrupt chunk at byte {c['offset']} "
                     f"({(c['end_ns'] - c['start_ns']) / 1e9:.2f} s of data): {c['reason']}")
    if r["orphan_messages"]:
        lines.append(f"  dropped {r['orphan_messages']} messages whose channel was in a lost chunk")
    return "\n".join(lines)
