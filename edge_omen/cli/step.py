"""`edge-omen step`: one incremental step offline (OMEN or a baseline), as the daemon would run it.

Writes the new checkpoint (--out), the label set of every new sequence in `labels/<id>/pseudo.v<N>.json`
beside it (the store's format; the next free version, so steps never overwrite each other's), the new
replay buffer's manifest (OUT.buffer.json, the next step's --replay), and a report with the filter's counts and each phase's time (OUT.step.json). Intermediate
state lives in --workdir (default OUT.work/): run the same command again after an interruption
(SIGINT/SIGTERM: exit 75) and it continues.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
from pathlib import Path
from typing import Any

from .. import durable
from ..errors import UsageError
from .arguments import add_device_flag, class_list, count, fraction, number, positive
from .output import add_json_flag, emit, table
from .signals import stop_on_signals
from .threads import add_threads_flag

NAME = "step"
AUDIENCE = "engineer"
HELP = "one incremental step offline: pseudo-label, filter, train stages 1 and 2, choose the replay buffer"

PHASE_TITLES = {"pseudo_label": "pseudo-labelling", "filter": "filtering", "stage1": "stage 1 (detection)",
                "stage2": "stage 2 (all + replay)", "replay_selection": "replay selection"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    from ..continual.methods import METHODS
    from ..continual.replay import STRATEGIES

    p = sub.add_parser(NAME, description=HELP)
    p.add_argument("--model", type=Path, required=True, metavar="PREV", help="the previous checkpoint")
    p.add_argument("--new", nargs="+", type=Path, required=True, metavar="DATA",
                   help="this step's sequences (folders or files), annotated for the new classes")
    p.add_argument("--classes", required=True, type=class_list, metavar="NEW[,...]", help="the new classes, comma-separated")
    p.add_argument("--replay", nargs="+", type=Path, metavar="BUFFER",
                   help="the replay buffer: a manifest (OUT.buffer.json of the last step) or sequence folders/files")
    p.add_argument("--out", type=Path, required=True, metavar="NEW_CKPT", help="the new checkpoint to write")
    p.add_argument("--method", choices=sorted(METHODS), default="omen")
    p.add_argument("--segmenter", type=Path, metavar="M.onnx", help="YOLO-seg ONNX (default: [segment] model)")
    p.add_argument("--masks", type=Path, metavar="DIR", help="precomputed masks: <sha256 or id>.npz per sequence")
    p.add_argument("--theta", default="0.3", metavar="T|auto",
                   help="proposal score threshold; auto: per old class, the one that separates the old model's "
                        "detections on the replay buffer best (0.3 for a class the buffer has no labels of)")
    p.add_argument("--replay-size", type=count, default=30, help="sequences in the new buffer")
    p.add_argument("--replay-strategy", choices=STRATEGIES, help="ablation: buffer selection (default: the method's)")
    p.add_argument("--filter", action=argparse.BooleanOptionalAction, default=None,
                   help="ablation: segmenter filter on or off (default: the method's)")
    p.add_argument("--epochs", metavar="N[,N2]", help="epochs of stage 1 and 2 (default 10,2)")
    p.add_argument("--lr-scale", type=positive, default=0.5, help="learning rates against the base step's")
    p.add_argument("--replay-fraction", type=fraction, default=0.25, help="share of stage-2 samples from the buffer")
    p.add_argument("--batch-size", type=count, default=2)
    p.add_argument("--clip-length", type=count, default=8, help="consecutive keyframes per clip")
    p.add_argument("--memory-budget-mb", type=count, metavar="N",
                   help="peak RSS stays under N: micro-batches and image cache planned from a measured probe before "
                        "each stage (exit 79 when even one clip does not fit)")
    p.add_argument("--device-memory-mb", type=number(int, least=0), default=0, metavar="N",
                   help="on a GPU: torch allocates at most N MB there; a keyframe that does not fit trains again at "
                        "half the micro-batch (exit 79 at 1; default 0: the whole GPU)")
    p.add_argument("--workdir", type=Path, metavar="DIR", help="intermediate state (default OUT.work/)")
    p.add_argument("--seed", type=int, default=0)
    add_device_flag(p, "every phase runs the models (the segmenter stays on the CPU)")
    add_threads_flag(p)
    add_json_flag(p)
    p.set_defaults(func=cmd_step)


def _theta(text: str, fallback: float) -> tuple[float, bool]:
    """--theta -> (the fixed θ, or for auto the fallback of a class calibration cannot tell; calibrate)."""
    if text == "auto":
        return fallback, True
    try:
        return float(text), False
    except ValueError:
        raise UsageError(f"--theta {text!r}: expected a number in [0, 1) or auto") from None


def _epochs(text: str | None) -> tuple[int | None, int | None]:
    if text is None:
        return None, None
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--epochs {text!r}: expected N or N,N2") from None
    if len(values) == 1:
        return values[0], values[0]
    if len(values) == 2:
        return values[0], values[1]
    raise UsageError(f"--epochs {text!r}: expected N or N,N2")


class _Bars:
    """One rich bar per phase on stderr (a terminal), else a line per phase every tenth of the way."""

    def __init__(self) -> None:
        self.rich = sys.stderr.isatty()
        self.tasks: dict[str, Any] = {}
        self.last: dict[str, int] = {}
        if self.rich:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

            self.bar = Progress(TextColumn("{task.description:<24}"), BarColumn(), TaskProgressColumn(),
                                TimeElapsedColumn(), console=Console(stderr=True))

    def __enter__(self) -> _Bars:
        if self.rich:
            self.bar.__enter__()
        return self

    def __call__(self, phase: str, fraction: float) -> None:
        if self.rich:
            if phase not in self.tasks:
                self.tasks[phase] = self.bar.add_task(PHASE_TITLES.get(phase, phase), total=1.0)
            self.bar.update(self.tasks[phase], completed=fraction)
            return
        tenth = int(fraction * 10)
        if self.last.get(phase, -1) != tenth:
            self.last[phase] = tenth
            sys.stderr.write(f"event=step_progress phase={phase} fraction={fraction:.2f}\n")

    def __exit__(self, *exc: object) -> None:
        if self.rich:
            self.bar.__exit__(*exc)  # type: ignore[arg-type]


def cmd_step(args: argparse.Namespace) -> int:
    from ..config import load_config
    from ..continual.buffer import BufferEntry, buffer_label_source, read_buffer, write_manifest
    from ..continual.masks import masks_directory
    from ..continual.step import StepSpec, run_step
    from ..model.checkpoint import read_meta
    from ..train.device import resolve_device
    from ..train.threads import use_threads

    device = resolve_device(args.device)
    adaptive = use_threads(args.threads)
    new_classes = args.classes
    out: Path = args.out
    durable.check_target(out)
    e1, e2 = _epochs(args.epochs)
    theta, calibrate = _theta(args.theta, StepSpec.theta)
    old = read_meta(args.model).classes
    entries = read_buffer(args.replay)
    spec = StepSpec(
        model=args.model, new=list(args.new), new_classes=new_classes, replay=[e.sequence for e in entries],
        replay_labels=buffer_label_source(entries, [*old, *new_classes]) if entries else None,
        workdir=args.workdir or out.with_name(out.name + ".work"), method=args.method, segmenter=args.segmenter,
        masks=masks_directory(args.masks) if args.masks else None, theta=theta, calibrate_theta=calibrate,
        replay_size=args.replay_size,
        epochs_stage1=e1, epochs_stage2=e2, lr_scale=args.lr_scale, memory_budget_mb=args.memory_budget_mb,
        seed=args.seed, filter=args.filter, replay_strategy=args.replay_strategy,
        replay_fraction=args.replay_fraction, batch_size=args.batch_size, clip_length=args.clip_length,
        segment=load_config(args.config, overrides=args.overrides).segment, adaptive_threads=adaptive, device=device,
        device_memory_mb=args.device_memory_mb)
    stop = threading.Event()
    undo = stop_on_signals(stop)
    try:
        with _Bars() as bars:
            result = run_step(spec, progress=bars, stop=stop)
    finally:
        undo()

    durable.atomic_write(out, result.checkpoint.read_bytes())
    written: dict[str, Path] = {}
    for ls in result.label_sets:
        written[ls.sequence_id] = _write_label_set(out.parent / "labels" / ls.sequence_id, ls)
    before = {os.path.abspath(e.sequence): e for e in entries}
    buffer = []
    for e in result.buffer:
        prior = before.get(os.path.abspath(e.sequence))
        if e.origin == "new":
            buffer.append(BufferEntry(e.sequence, e.sequence_id, e.cls, e.score, e.gt_classes,
                                      written.get(e.sequence_id), "new"))
        else:  # an older sequence keeps the labels it came with
            buffer.append(BufferEntry(e.sequence, e.sequence_id, e.cls, e.score,
                                      prior.gt_classes if prior else e.gt_classes, prior.labels if prior else None))
    buffer_file = out.with_name(out.stem + ".buffer.json")
    if buffer:
        write_manifest(buffer_file, buffer, classes=result.classes, size=args.replay_size, model=str(out),
                       strategy=args.replay_strategy or _method_replay(args.method))
    report = {"checkpoint": str(out), "classes": result.classes, "method": result.method,
              "label_sets": {k: str(v) for k, v in written.items()},
              "buffer_manifest": str(buffer_file) if buffer else None,
              "buffer": [b.to_json(out.parent) for b in buffer],
              "theta": result.theta, "filter_stats": result.filter_stats, "phase_seconds": result.phase_seconds,
              "peak_rss_mb": result.peak_rss_mb, "memory_plan": result.memory, "device": str(device),
              **({"device_peak_mb": result.device_peak_mb} if result.device_peak_mb is not None else {}),
              "workdir": str(spec.workdir)}
    durable.atomic_write_json(out.with_name(out.stem + ".step.json"), report)
    emit(args, report, _text)
    return 0


def _method_replay(name: str) -> str | None:
    from ..continual.methods import METHODS

    return METHODS[name].replay


def _write_label_set(folder: Path, ls: Any) -> Path:
    """The next version in the folder, as the store numbers them, so a second step over the same
    sequences (another class, another method) does not overwrite the first's; the same labels again
    (a rerun) are the version already there."""
    from ..store.labels import LabelSet, to_json

    folder = durable.make_dirs(folder)
    versions = sorted(int(v) for p in folder.glob(f"{ls.name}.v*.json")
                      if (v := p.name[len(ls.name) + 2:-len(".json")]).isdigit())
    for v in versions:
        path = folder / f"{ls.name}.v{v}.json"
        if json.loads(path.read_bytes()) == to_json(LabelSet(**{**ls.__dict__, "version": v})):
            return path
    v = (versions[-1] if versions else 0) + 1
    path = folder / f"{ls.name}.v{v}.json"
    durable.atomic_write_json(path, to_json(LabelSet(**{**ls.__dict__, "version": v})))
    return path


def _text(r: dict[str, Any]) -> str:
    lines = [f"wrote {r['checkpoint']}: classes {','.join(r['classes'])} ({r['method']})"]
    if r["theta"]:
        lines.append("proposal θ: " + ", ".join(f"{c} {t:g}" for c, t in r["theta"].items()))
    if r["filter_stats"]:
        rows = [[c, *(s.get(k, 0) for k in ("proposals", "accepted", "zero_weighted", "skipped", "unfiltered"))]
                for c, s in r["filter_stats"].items()]
        lines += ["", table(rows, ["class", "proposals", "accepted", "zero-weighted", "skipped", "unfiltered"])]
    lines += ["", table([[PHASE_TITLES[k], f"{v:.1f}"] for k, v in r["phase_seconds"].items()], ["phase", "seconds"])]
    if r["buffer"]:
        counts: dict[str, int] = {}
        for b in r["buffer"]:
            counts[b["class"]] = counts.get(b["class"], 0) + 1
        lines += ["", f"replay buffer ({len(r['buffer'])} sequences, {r['buffer_manifest']}): "
                  + ", ".join(f"{c} {n}" for c, n in counts.items())]
    if r["label_sets"]:
        lines.append(f"label sets: {len(r['label_sets'])} in {Path(r['checkpoint']).parent / 'labels'}")
    return "\n".join(lines)
