"""`edge-omen splits nuscenes`: the paper's class-incremental splits of imported scenes (docs/nuscenes.md)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .arguments import count
from .output import add_json_flag, emit, table

NAME = "splits"
AUDIENCE = "researcher"
HELP = "class-incremental splits of imported datasets (the paper's nuScenes settings)"
MANIFEST = "splits.json"


def add_parser(sub: argparse._SubParsersAction) -> None:
    from ..datasets.nuscenes.splits import ALL, GROUP_SIZES, SCENES_PER_CLASS

    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="splits_command", required=True, metavar="DATASET")
    n = s.add_parser("nuscenes", help="per-class (7 steps) or group (3 steps) split; a step = a folder of sequences")
    n.add_argument("--sequences", nargs="+", type=Path, required=True, metavar="DIR_OR_FILE",
                   help="sequences from `edge-omen import nuscenes`")
    n.add_argument("--setting", required=True, choices=("per-class", "group"))
    n.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help=f"{MANIFEST} and one folder per step (step-I-NAME/) go here")
    n.add_argument("--seed", type=int, default=0)
    n.add_argument("--from-split", metavar="SPLIT",
                   help=f"official split the training scenes come from (default: train, mini_train for v1.0-mini; "
                        f"{ALL}: every scene given)")
    n.add_argument("--scenes-per-class", type=count, default=SCENES_PER_CLASS, metavar="N",
                   help=f"per-class: scenes sampled per class (default {SCENES_PER_CLASS})")
    n.add_argument("--group-sizes", default=",".join(map(str, GROUP_SIZES)), metavar="A,B,C",
                   help="group: scenes per step for 700 training scenes (default %(default)s; scaled to the count)")
    n.add_argument("--manifest-only", action="store_true", help=f"write {MANIFEST} only, no step folders")
    add_json_flag(n)
    n.set_defaults(func=cmd_nuscenes)


def cmd_nuscenes(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from .. import durable
    from ..datasets.nuscenes.splits import make_split, read_scene_info, step_dir
    from ..datasets.relabel import relabelled_copy
    from ..sequence.find import find_sequences
    from ..errors import UsageError
    from ..sequence.reader import SequenceReader

    try:
        sizes = tuple(int(v) for v in args.group_sizes.split(","))
    except ValueError:
        raise UsageError(f"--group-sizes {args.group_sizes!r} is not a comma-separated list of numbers") from None
    if args.scenes_per_class < 1 or any(v < 1 for v in sizes):
        raise UsageError("--scenes-per-class and --group-sizes must be positive")
    infos = [read_scene_info(p) for p in find_sequences(args.sequences)]
    split = make_split(infos, args.setting, args.seed, args.from_split, args.scenes_per_class, sizes)
    durable.make_dirs(args.out)
    manifest = split.to_dict()
    durable.atomic_write_json(args.out / MANIFEST, manifest)
    written = 0
    if not args.manifest_only:
        by_name = {i.name: i for i in infos}
        total = sum(len(st.scenes) for st in split.steps)
        console = Console(stderr=True)
        with Progress(TextColumn("splits"), BarColumn(), MofNCompleteColumn(), TextColumn("step sequences"),
                      console=console, transient=True, disable=not console.is_terminal) as bar:
            task = bar.add_task("", total=total)
            for st in split.steps:
                folder = durable.make_dirs(args.out / step_dir(st))
                for name in st.scenes:
                    dst = folder / by_name[name].path.name
                    if not (dst.exists() and SequenceReader(dst).meta.annotated_classes == st.classes):
                        relabelled_copy(by_name[name].path, dst, st.classes)
                        written += 1
                    bar.advance(task)
    result: dict[str, Any] = {"out": str(args.out), "manifest": str(args.out / MANIFEST), "written": written,
                              **manifest}
    emit(args, result, _text)
    return 0


def _text(r: dict[str, Any]) -> str:
    rows = [[s["index"], s["name"], ",".join(s["classes"]), len(s["scenes"]), s["dir"]] for s in r["steps"]]
    return "\n".join([
        f"{r['setting']} split of the {r['source_split']} scenes, seed {r['seed']}: {r['manifest']}"
        f" ({r['written']} step sequences written)",
        table(rows, ["step", "name", "classes", "scenes", "folder"]),
        f"evaluate on the {len(r['validation'])} validation scenes, every class labelled"])
