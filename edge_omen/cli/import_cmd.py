"""`edge-omen import nuscenes`: nuScenes-format scenes -> sequences (docs/nuscenes.md)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from .arguments import number
from .output import add_json_flag, emit, table

NAME = "import"
AUDIENCE = "researcher"
HELP = "import a public dataset (nuScenes) as sequences"


def add_parser(sub: argparse._SubParsersAction) -> None:
    from ..datasets.nuscenes.classes import IMPORTABLE_CLASSES, PAPER_CLASSES
    from ..datasets.nuscenes.images import DEFAULT_SIZE, JPEG_QUALITY
    from ..datasets.nuscenes.tables import VERSIONS

    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="import_command", required=True, metavar="DATASET")
    n = s.add_parser("nuscenes", help="each scene becomes one sequence; resumable (finished scenes are skipped)")
    n.add_argument("--dataroot", type=Path, required=True, metavar="DIR",
                   help="the folder holding v1.0-*/ (tables) and samples/ (images)")
    n.add_argument("--version", required=True, choices=VERSIONS)
    n.add_argument("--out", type=Path, required=True, metavar="DIR", help="one SCENE.mcap per scene goes here")
    n.add_argument("--scenes", nargs="+", metavar="NAME", help="scene names (default: every scene of the version)")
    n.add_argument("--classes", nargs="+", metavar="CLASS",
                   help=f"classes to import (default: the paper's {', '.join(PAPER_CLASSES)}; "
                        f"known: {', '.join(IMPORTABLE_CLASSES)})")
    n.add_argument("--image-size", default=DEFAULT_SIZE, metavar="WxH|native",
                   help=f"camera images are scaled and cropped to this (default {DEFAULT_SIZE}, the paper's input)")
    n.add_argument("--jpeg-quality", type=number(int, least=1, most=100), default=JPEG_QUALITY, metavar="Q")
    n.add_argument("--keep-empty-boxes", action="store_true",
                   help="keep boxes without lidar or radar points (the devkit does not evaluate them)")
    n.add_argument("--overwrite", action="store_true", help="redo scenes that are already imported")
    add_json_flag(n)
    n.set_defaults(func=cmd_nuscenes)


def cmd_nuscenes(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from ..datasets.nuscenes.classes import parse_classes
    from ..datasets.nuscenes.images import ImageFit
    from ..datasets.nuscenes.importer import Importer, ImportSpec
    from ..errors import Interrupted

    spec = ImportSpec(dataroot=args.dataroot, version=args.version, out=args.out,
                      scenes=tuple(args.scenes) if args.scenes else None,
                      classes=parse_classes(args.classes) if args.classes else parse_classes(None),
                      image_fit=ImageFit.parse(args.image_size, args.jpeg_quality),
                      keep_empty_boxes=args.keep_empty_boxes, overwrite=args.overwrite)
    start = time.perf_counter()
    importer = Importer(spec)
    load_s = time.perf_counter() - start
    done = []
    console = Console(stderr=True)
    columns = (TextColumn("import nuscenes"), BarColumn(), MofNCompleteColumn(), TextColumn("scenes {task.description}"),
               TimeRemainingColumn())
    try:
        with Progress(*columns, console=console, transient=True, disable=not console.is_terminal) as bar:
            task = bar.add_task("", total=len(importer.scenes))
            for result in importer.run():
                done.append(result)
                bar.update(task, advance=1, description=result.scene)
    except KeyboardInterrupt:
        raise Interrupted(f"stopped after {len(done)} of {len(importer.scenes)} scenes",
                          "run the same command again to resume") from None
    emit(args, _summary(spec, done, load_s, time.perf_counter() - start), _text)
    return 0


def _summary(spec: Any, done: list[Any], load_s: float, total_s: float) -> dict[str, Any]:
    imported = [r for r in done if not r.skipped]
    boxes: dict[str, int] = {c: 0 for c in spec.classes}
    dropped: dict[str, int] = {}
    for r in done:
        for c, n in r.boxes.items():
            boxes[c] = boxes.get(c, 0) + n
        for k, n in r.dropped.items():
            dropped[k] = dropped.get(k, 0) + n
    scene_s = sum(r.seconds for r in imported)
    return {"out": str(spec.out), "version": spec.version, "classes": list(spec.classes),
            "image_size": spec.image_fit.describe(), "scenes": len(done), "imported": len(imported),
            "skipped": len(done) - len(imported), "keyframes": sum(r.keyframes for r in done), "boxes": boxes,
            "dropped": dropped, "velocity_unknown": sum(r.velocity_unknown for r in done),
            "tables_s": round(load_s, 3), "elapsed_s": round(total_s, 3),
            "s_per_scene": round(scene_s / len(imported), 3) if imported else None,
            "files": [Path(r.path).name for r in done]}


def _text(r: dict[str, Any]) -> str:
    lines = [f"{r['imported']} scenes imported, {r['skipped']} already there ({r['keyframes']} keyframes, "
             f"images {r['image_size']}) into {r['out']} in {r['elapsed_s']:.1f} s "
             f"(tables {r['tables_s']:.1f} s" + (f", {r['s_per_scene']:.2f} s per scene)" if r["s_per_scene"] else ")")]
    lines.append(table([[c, n] for c, n in r["boxes"].items()], ["class", "boxes"]))
    lines.append(f"not imported: {r['dropped'].get('class', 0)} boxes of other classes, "
                 f"{r['dropped'].get('no_points', 0)} without lidar/radar points; "
                 f"{r['velocity_unknown']} boxes without a velocity (written as 0)")
    return "\n".join(lines)
