"""`edge-omen sim`: generate simulated sequences, preview them, report their class and motion mix."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from .arguments import count, number
from .output import add_json_flag, emit, human_bytes, table

NAME = "sim"
AUDIENCE = "researcher"
HELP = "the simulated driving world: generate sequences, preview them, report their mix"


def add_parser(sub: argparse._SubParsersAction) -> None:
    from ..sim.ego import PLAN_KINDS
    from ..sim.look import TIMES, WEATHERS
    from ..sim.rig import DEFAULT_PRESET, PRESETS
    from ..sim.roads import LAYOUTS

    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="sim_command", required=True, metavar="SUBCOMMAND")
    g = s.add_parser("generate", help="write N deterministic sequences (same seed and version: same bytes); "
                                    "run again after an interruption, it continues")
    g.add_argument("--out", type=Path, required=True, help="directory for the .mcap files and dataset.json")
    g.add_argument("--sequences", type=count, required=True, metavar="N")
    g.add_argument("--seed", type=int, required=True, metavar="S")
    g.add_argument("--preset", default=DEFAULT_PRESET, metavar="NAME",
                   help=f"camera rig and length: {', '.join(PRESETS)} (default {DEFAULT_PRESET})")
    g.add_argument("--classes", nargs="+", metavar="CLASS",
                   help="classes to annotate (default: all); others still appear, unlabelled")
    g.add_argument("--only", nargs="+", metavar="CLASS", help="classes that appear at all (default: all)")
    g.add_argument("--keyframes", type=count, metavar="K", help="keyframes per sequence (default: the preset's)")
    g.add_argument("--layout", choices=LAYOUTS, help="road layout of every sequence (default: sampled)")
    g.add_argument("--time-of-day", choices=TIMES, help="(default: sampled)")
    g.add_argument("--weather", choices=WEATHERS, help="(default: sampled)")
    g.add_argument("--ego-plan", choices=PLAN_KINDS, help="what the ego does (default: sampled)")
    g.add_argument("--jobs", type=count, default=1, metavar="J", help="processes (default 1)")
    g.add_argument("--overwrite", action="store_true",
                   help="write every sequence again and replace another dataset in --out (without it, the same "
                        "command again continues a cut-off run)")
    add_json_flag(g)
    g.set_defaults(func=cmd_generate)
    v = s.add_parser("preview", help="PNG of one keyframe: cameras with boxes beside a bird's-eye view")
    v.add_argument("file", type=Path)
    v.add_argument("--out", type=Path, required=True, metavar="PNG")
    v.add_argument("--keyframe", type=number(int, least=0), default=0, metavar="I")
    v.add_argument("--scale", type=number(float, above=0.0, most=16.0), default=2.0,
                   help="camera image enlargement (default 2, at most 16)")
    add_json_flag(v)
    v.set_defaults(func=cmd_preview)
    m = s.add_parser("mix", help="class mix and motion-profile mix (static/linear/non-linear) of sequences")
    m.add_argument("paths", type=Path, nargs="+", help="sequence files or directories of them")
    m.add_argument("--markdown", action="store_true", help="print the tables as Markdown")
    add_json_flag(m)
    m.set_defaults(func=cmd_mix)
    gal = s.add_parser("gallery", help="picture of every class in front of the camera, moving and parked")
    gal.add_argument("--out", type=Path, required=True, metavar="PNG|JPG")
    gal.add_argument("--seed", type=number(int, least=0), default=0)
    add_json_flag(gal)
    gal.set_defaults(func=cmd_gallery)
    r = s.add_parser("presets", help="the camera rigs and their sizes")
    add_json_flag(r)
    r.set_defaults(func=cmd_presets)


def cmd_generate(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from ..errors import Interrupted
    from ..sim.classes import parse_classes
    from ..sim.generate import DatasetSpec, plan_dataset, write_dataset
    from ..sim.rig import preset
    from ..sim.scene import SceneOptions

    only = parse_classes(args.only, "--only")
    spec = DatasetSpec(
        out=args.out, sequences=args.sequences, seed=args.seed, preset=preset(args.preset),
        classes=parse_classes(args.classes, "--classes") if args.classes else only, only=only,
        keyframes=args.keyframes,
        options=SceneOptions(layout=args.layout, time_of_day=args.time_of_day, weather=args.weather,
                             ego_plan=args.ego_plan),
    )
    start = time.perf_counter()
    done = []
    plan = plan_dataset(spec, jobs=args.jobs, overwrite=args.overwrite)
    columns = (TextColumn("sim generate"), BarColumn(), MofNCompleteColumn(), TextColumn("sequences"),
               TimeRemainingColumn())
    console = Console(stderr=True)
    with Progress(*columns, console=console, transient=True, disable=not console.is_terminal) as bar:
        task = bar.add_task("generate", total=len(plan.todo))
        try:
            for summary in write_dataset(plan, jobs=args.jobs):
                done.append(summary)
                bar.advance(task)
        except KeyboardInterrupt:
            raise Interrupted(f"stopped after {len(plan.kept) + len(done)} of {args.sequences} sequences "
                              f"(dataset.json lists them)", "run the same command again to write the rest") from None
    elapsed = time.perf_counter() - start
    keyframes = sum(s.keyframes for s in done)
    size = sum(s.bytes for s in done)
    from ..sim import SIM_VERSION

    result = {
        "out": str(args.out), "sim_version": SIM_VERSION, "seed": args.seed, "preset": spec.preset.name,
        "classes": list(spec.classes), "only": list(spec.only), "sequences": len(done), "keyframes": keyframes,
        "bytes": size, "bytes_per_keyframe": round(size / keyframes) if keyframes else None,
        "elapsed_s": round(elapsed, 3), "keyframes_per_s": round(keyframes / elapsed, 2) if keyframes else None,
        "files": [Path(s.path).name for s in done], "kept": [Path(s.path).name for s in plan.kept],
    }
    emit(args, result, _generate_text)
    return 0


def _generate_text(r: dict[str, Any]) -> str:
    kept = f"; kept {len(r['kept'])} written before" if r["kept"] else ""
    if not r["sequences"]:
        return f"{r['out']} already holds all {len(r['kept'])} sequences of this dataset: nothing to write"
    return (f"wrote {r['sequences']} sequence{'s' if r['sequences'] != 1 else ''} ({r['keyframes']} keyframes, {human_bytes(r['bytes'])}, "
            f"{human_bytes(r['bytes_per_keyframe'])} per keyframe) to {r['out']} in {r['elapsed_s']:.1f} s "
            f"({r['keyframes_per_s']:.1f} keyframes/s){kept}; preset {r['preset']}, sim {r['sim_version']}, "
            f"seed {r['seed']}")


def cmd_preview(args: argparse.Namespace) -> int:
    from ..viz.preview import write_preview

    out = write_preview(args.file, args.out, args.keyframe, scale=args.scale)
    emit(args, {"file": str(args.file), "keyframe": args.keyframe, "png": str(out)},
         lambda r: f"wrote {r['png']} (keyframe {r['keyframe']} of {r['file']})")
    return 0


def cmd_gallery(args: argparse.Namespace) -> int:
    from ..sim.gallery import class_gallery
    from ..viz.picture import write_picture

    out = write_picture(args.out, class_gallery(args.seed), (".png", ".jpg"))
    emit(args, {"png": str(out)}, lambda r: f"wrote {r['png']}")
    return 0


def cmd_mix(args: argparse.Namespace) -> int:
    from ..sequence.find import find_sequences
    from ..sim.mix import dataset_mix, markdown

    mix = dataset_mix(find_sequences(args.paths))
    if args.markdown and not args.json:
        print(markdown(mix))
        return 0
    emit(args, mix.to_dict(), lambda d: markdown(mix))
    return 0


def cmd_presets(args: argparse.Namespace) -> int:
    from ..sim.rig import PRESETS

    result = {name: {"cameras": [c.name for c in p.cameras], "width": p.width, "height": p.height,
                     "keyframes": p.keyframes, "keyframe_hz": p.keyframe_hz, "description": p.description}
              for name, p in PRESETS.items()}
    emit(args, result, lambda r: table([[n, len(v["cameras"]), f"{v['height']}x{v['width']}", v["keyframes"],
                                          v["description"]] for n, v in r.items()],
                                        ["preset", "cameras", "size", "keyframes", "what"]))
    return 0
