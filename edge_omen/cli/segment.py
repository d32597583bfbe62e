"""`edge-omen segment`: inspect, run, train and evaluate the open-vocabulary segmenter (YOLO-seg ONNX)."""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..config import load_config
from ..durable import atomic_write
from ..errors import BadInput, OutputError, UsageError
from .arguments import class_list, count, number, positive
from .output import add_json_flag, emit, table

NAME = "segment"
AUDIENCE = "engineer"
HELP = "the open-vocabulary segmenter: inspect, run, train, evaluate (YOLO-seg ONNX)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="segment_command", required=True, metavar="SUBCOMMAND")

    info = s.add_parser("info", help="names, input size, layout and runtime support of a model")
    info.add_argument("model", type=Path, nargs="?", help="ONNX file (default: segment.model)")
    add_json_flag(info)
    info.set_defaults(func=cmd_info)

    run = s.add_parser("run", help="segment a sequence's keyframes: counts per camera, overlay PNGs")
    run.add_argument("--model", type=Path, help="ONNX file (default: segment.model)")
    run.add_argument("--sequence", type=Path, required=True, metavar="FILE")
    run.add_argument("--classes", type=class_list, help="comma-separated class names to return (default: all the model knows)")
    run.add_argument("--out", type=Path, metavar="DIR", help="write one overlay PNG per keyframe and camera here")
    run.add_argument("--runtime", choices=("opencv", "onnxruntime"), help="default: segment.runtime")
    run.add_argument("--keyframes", type=count, metavar="N", help="only the first N keyframes")
    add_json_flag(run)
    run.set_defaults(func=cmd_run)

    tr = s.add_parser("train", help="train the simulated-world segmenter on simulated sequences, export ONNX")
    tr.add_argument("--data", type=Path, nargs="+", required=True, metavar="PATH",
                    help="simulated sequences (.mcap files or directories of them)")
    tr.add_argument("--out", type=Path, required=True, metavar="M.onnx")
    tr.add_argument("--layout", choices=("v8", "end2end"), default="v8", help="output layout (default: v8)")
    tr.add_argument("--minutes", type=positive, default=30.0,
                    help="compute budget: minutes of the process's CPU time per thread (default: 30)")
    tr.add_argument("--imgsz", default="128,352", metavar="H,W", help="model input size (default: 128,352)")
    tr.add_argument("--width", type=count, default=16, help="network width (channels at stride 2; default: 16)")
    tr.add_argument("--batch", type=count, default=16)
    tr.add_argument("--every", type=count, default=1, metavar="N", help="use every N-th keyframe (default: 1)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=count, default=2, help="torch CPU threads (default: 2; on a busy shared "
                                                          "machine 1 is often faster)")
    tr.add_argument("--init", type=Path, metavar="W.pt", help="start from the weights of an earlier run "
                                                           "(written beside its --out as M.pt; any --imgsz)")
    tr.add_argument("--export-both", action="store_true",
                    help="also write the other layout beside --out (M.end2end.onnx or M.v8.onnx), same weights")
    add_json_flag(tr)
    tr.set_defaults(func=cmd_train)

    ev = s.add_parser("eval", help="mask precision and recall per class at IoU 0.5 on simulated sequences")
    ev.add_argument("--model", type=Path, help="ONNX file (default: segment.model)")
    ev.add_argument("--data", type=Path, nargs="+", required=True, metavar="PATH")
    ev.add_argument("--runtime", choices=("opencv", "onnxruntime"), help="default: segment.runtime")
    ev.add_argument("--every", type=count, default=1, metavar="N", help="every N-th keyframe (default: 1)")
    ev.add_argument("--min-pixels", type=number(int, least=0), default=None, metavar="P",
                    help="ignore ground-truth instances with fewer visible pixels (default: 30)")
    add_json_flag(ev)
    ev.set_defaults(func=cmd_eval)


def _settings(args: argparse.Namespace) -> Any:
    """The [segment] section with this command's flags applied."""
    overrides = list(args.overrides)
    model = getattr(args, "model", None)
    if model is not None:
        overrides.append(f"segment.model={model}")
    if getattr(args, "runtime", None):
        overrides.append(f"segment.runtime={args.runtime}")
    return load_config(args.config, overrides=overrides).segment


def cmd_info(args: argparse.Namespace) -> int:
    from ..segment.runtime import RUNTIMES, GraphRunner, support
    from ..segment.selftest import check
    from ..segment.yolo import read_yolo_seg

    cfg = _settings(args)
    info = read_yolo_seg(cfg.model)
    runtimes: dict[str, str] = {}
    for rt in RUNTIMES:
        why = support(rt, info.layout)
        if why is None:
            try:
                check(rt, info.layout, cfg.threads)
                GraphRunner(info, rt, cfg.threads)
                why = "ok"
            except Exception as e:  # noqa: BLE001  (an EdgeOmenError with its reason, shown per runtime)
                why = str(e)
        runtimes[rt] = why
    result = info.summary() | {"runtimes": runtimes}
    extra = {k: v for k, v in info.onnx.metadata.items() if k in ("sim_version", "train_command", "date")}
    result |= extra
    emit(args, result, _info_text)
    return 0


def _info_text(r: dict[str, Any]) -> str:
    lines = [
        f"{r['path']}: YOLO-seg, {r['layout']} layout ({r['layout_from']}), input {r['imgsz'][0]}x{r['imgsz'][1]}, "
        f"stride {r['stride']}, batch {r['batch']}, opset {r['opset']}",
        f"  {r['nc']} classes: {', '.join(r['names'])}",
        "  outputs: " + ", ".join(f"{o['name']} {o['shape']}" for o in r["outputs"]),
    ]
    if r.get("description"):
        lines.append(f"  {r['description']} ({r.get('author', '')}; {r.get('license', '')})")
    if r.get("sim_version"):
        lines.append(f"  trained on the simulated world {r['sim_version']}: {r.get('train_command', '')}")
    lines.extend(f"  runtime {rt}: {why}" for rt, why in r["runtimes"].items())
    return "\n".join(lines)


def cmd_run(args: argparse.Namespace) -> int:
    from ..segment.overlay import draw, encode_png
    from ..segment.segmenter import OnnxSegmenter
    from ..sequence.reader import SequenceReader

    if args.keyframes is not None and args.keyframes < 1:
        raise UsageError("--keyframes must be at least 1")
    cfg = _settings(args)
    seg = OnnxSegmenter.from_config(cfg)
    classes = list(args.classes) if args.classes else list(seg.vocabulary)
    if not classes:
        raise UsageError("--classes names no class", f"the model knows: {', '.join(seg.vocabulary)}")
    reader = SequenceReader(args.sequence)
    if args.out:
        try:
            args.out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"cannot create {args.out}: {e.strerror}") from None
    frames: list[dict[str, Any]] = []
    totals = dict.fromkeys(classes, 0)
    overlays: list[str] = []
    seconds = 0.0
    for kf in reader.keyframes(with_gt=False):
        if args.keyframes is not None and len(frames) >= args.keyframes:
            break
        images = _images(kf, args.sequence)
        t0 = time.perf_counter()
        result = seg.segment(images, classes).require_known()
        seconds += time.perf_counter() - t0
        counts = result.counts()
        for per_cam in counts.values():
            for c, n in per_cam.items():
                totals[c] += n
        frames.append({"index": kf.index, "cameras": counts})
        if args.out:
            for cam, insts in result.items():
                path = args.out / f"kf{kf.index:04d}_{cam}.png"
                atomic_write(path, encode_png(draw(images[cam], insts, f"{cam} kf {kf.index}")))
                overlays.append(str(path))
    out = {"model": str(cfg.model), "runtime": seg.runtime, "layout": seg.info.layout,
           "sequence": str(args.sequence), "classes": classes, "keyframes": len(frames), "totals": totals,
           "ms_per_keyframe": round(1000 * seconds / max(len(frames), 1), 1), "frames": frames,
           "overlays": overlays}
    emit(args, out, _run_text)
    return 0


def _images(kf: Any, where: Path) -> dict[str, Any]:
    try:
        return {cam: kf.image(cam) for cam in kf.images}
    except ValueError as e:  # an undecodable JPEG in the file
        raise BadInput(f"{where}: {e}") from None


def _run_text(r: dict[str, Any]) -> str:
    lines = [f"{r['sequence']}: {r['keyframes']} keyframes with {Path(r['model']).name} on {r['runtime']} "
             f"({r['layout']}), {r['ms_per_keyframe']} ms per keyframe"]
    rows = [[f["index"], cam, *(c[k] for k in r["classes"])] for f in r["frames"] for cam, c in f["cameras"].items()]
    lines.append(table(rows, ["keyframe", "camera", *r["classes"]]))
    lines.append("total: " + ", ".join(f"{k} {v}" for k, v in r["totals"].items()))
    if r["overlays"]:
        lines.append(f"wrote {len(r['overlays'])} overlay PNGs to {Path(r['overlays'][0]).parent}")
    return "\n".join(lines)


def cmd_train(args: argparse.Namespace) -> int:
    import shlex
    import sys

    from .. import sim
    from ..sequence.find import find_sequences
    from ..segment.train import TrainConfig, train
    from ..sequence.reader import SequenceReader
    from ..sim.classes import CLASS_NAMES

    try:
        h, w = (int(v) for v in args.imgsz.split(","))
    except ValueError:
        raise UsageError(f"--imgsz {args.imgsz!r} is not H,W") from None
    files = find_sequences(args.data)
    versions = {SequenceReader(f).meta.sim_version for f in files}
    if None in versions or len(versions) != 1:
        raise UsageError(f"--data must be simulated sequences of one world version, found {sorted(map(str, versions))}")
    (version,) = versions
    if version != sim.SIM_VERSION:
        sys.stderr.write(f"edge-omen: warning: the data is sim {version}, this build's world is {sim.SIM_VERSION}\n")
    command = "edge-omen segment train " + " ".join(shlex.quote(a) for a in sys.argv[3:] if a != "--json") \
        if sys.argv[1:3] == ["segment", "train"] else "edge-omen segment train (called from Python)"
    cfg = TrainConfig(tuple(args.data), args.out, CLASS_NAMES, args.layout, args.minutes, (h, w), args.width,
                      args.batch, every=args.every, seed=args.seed, threads=args.threads, init=args.init,
                      extra_metadata={"sim_version": version, "train_command": command}, export_both=args.export_both)
    report = train(cfg, log=(lambda m: sys.stderr.write(m + "\n")))
    emit(args, asdict(report) | {"sim_version": version, "train_command": command},
         lambda r: f"trained {r['out']}: {r['steps']} steps, {r['images']} images in {r['compute_seconds'] / 60:.1f} "
                   f"compute min ({r['seconds'] / 60:.1f} wall), "
                   f"{r['parameters']} parameters, {r['bytes'] / 1e6:.2f} MB ({r['layout']} layout, sim {version})")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from ..sequence.find import find_sequences
    from ..segment.evaluate import MIN_PIXELS, evaluate
    from ..segment.segmenter import OnnxSegmenter

    cfg = _settings(args)
    seg = OnnxSegmenter.from_config(cfg)
    if args.every < 1:
        raise UsageError("--every must be at least 1")
    result = evaluate(seg, find_sequences(args.data), every=args.every,
                      min_pixels=MIN_PIXELS if args.min_pixels is None else args.min_pixels)
    result = {"model": str(cfg.model), "runtime": seg.runtime, "layout": seg.info.layout,
              "score_threshold": cfg.score_threshold} | result
    emit(args, result, _eval_text)
    return 0


def _eval_text(r: dict[str, Any]) -> str:
    def f(v: Any) -> str:
        return "-" if v is None else f"{v:.3f}"

    rows = [[c, s["instances"], s["tp"], s["fp"], s["fn"], f(s["precision"]), f(s["recall"]), s["confused"],
             s["small"], f(s["small_recall"])] for c, s in (r["classes"] | {"all": r["all"]}).items()]
    head = (f"{Path(r['model']).name} on {r['runtime']} ({r['layout']}), {r['keyframes']} keyframes / {r['images']} "
            f"images, mask IoU >= {r['iou']}, score > {r['score_threshold']}, instances of >= {r['min_pixels']} px, "
            f"{r['ms_per_keyframe']} ms per keyframe")
    return head + "\n" + table(rows, ["class", "instances", "tp", "fp", "fn", "precision", "recall", "confused",
                                      "small", "small recall"])
