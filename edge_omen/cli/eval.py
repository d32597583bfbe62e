"""`edge-omen eval`: score a trained model on sequences (mAP_f, EPA, detection AP, AMOTA)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..durable import atomic_write, check_folder, check_target
from ..errors import BadInput, UsageError
from ..model.checkpoint import load_checkpoint
from ..model.inference import DEFAULT_MIN_SCORE
from ..sequence.find import find_sequences
from ..sequence.reader import SequenceReader
from ..train.data import build_index, frame_targets
from ..train.evaluation import evaluate_model, predict_sequences
from ..viz.picture import check_picture_target, write_picture
from .arguments import add_device_flag, class_list, count, fraction, number
from .output import add_json_flag, emit, table

NAME = "eval"
AUDIENCE = "researcher"
HELP = "score a trained model on sequences: mAP_f per profile and class, EPA, detection AP, AMOTA"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--model", type=Path, metavar="CKPT")
    which.add_argument("--snapshots", type=Path, nargs="+", metavar="DIR",
                       help="score every snapshot of a run (train --snapshot-every): a learning curve; several "
                            "DIRs: runs each continued (--init) from the one before, minutes added up")
    p.add_argument("--curve", type=Path, metavar="PNG", help="with --snapshots: draw AP and mAP_f against minutes")
    p.add_argument("--data", nargs="+", required=True, metavar="DIR_OR_FILE", help="sequence directories or files")
    p.add_argument("--classes", type=class_list, help="comma-separated classes to score (default: the model's)")
    p.add_argument("--out", type=Path, metavar="REPORT.md", help="write a Markdown report")
    p.add_argument("--pictures", type=Path, metavar="DIR", help="write a few bird's-eye-view PNGs here")
    p.add_argument("--min-score", type=fraction, default=DEFAULT_MIN_SCORE, help="lowest detection score scored")
    p.add_argument("--nms-radius", type=number(least=0.0), metavar="M",
                   help="drop a detection within M metres (bird's-eye) of a better one of its class "
                        "(default: the model's own, train --nms-radius; 0: off)")
    p.add_argument("--threads", type=count, default=2, help="torch threads")
    add_device_flag(p, "the model runs")
    add_json_flag(p)
    p.set_defaults(func=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
    from ..train.device import resolve_device

    if args.nms_radius is not None and args.nms_radius < 0:
        raise UsageError(f"--nms-radius must be at least 0, got {args.nms_radius:g}")
    torch.set_num_threads(max(1, args.threads))
    device = resolve_device(args.device)
    if args.out:
        check_target(args.out)
    if args.curve:
        check_picture_target(args.curve, "--curve")
    if args.pictures:
        check_folder(args.pictures)
    paths = find_sequences(args.data)
    _require_keyframes(args.data, paths)
    if args.snapshots:
        return _curve(args, paths, device)
    model, meta, _ = load_checkpoint(args.model)
    model.to(device)
    classes = list(args.classes) if args.classes else list(model.classes)
    preds = predict_sequences(model, paths, args.min_score, nms_radius_m=args.nms_radius)
    report = evaluate_model(model, paths, classes, predictions=preds)
    pictures = _pictures(args.pictures, paths, preds, classes) if args.pictures else []
    result: dict[str, Any] = {"model": str(args.model), "sequences": len(paths), "classes": classes,
                              "nms_radius_m": model.cfg.nms_radius_m if args.nms_radius is None else args.nms_radius,
                              "model_sim_version": meta.sim_version, **report.to_dict(), "pictures": pictures}
    if args.out:
        head = (f"# Evaluation of {args.model.name}\n\n{len(paths)} sequences, classes {', '.join(classes)}, "
                f"model trained on sim {meta.sim_version}.\n\n")
        atomic_write(args.out, head + report.markdown())
    emit(args, result, lambda r: "\n".join([_text(report.summary()), *report.notes]))
    return 0


def _require_keyframes(data: list[str], paths: list[Path]) -> None:
    """Scoring data without a keyframe prints a table of dashes: refuse it before any model runs."""
    for path in paths:
        if next(iter(SequenceReader(path).keyframes(with_images=False, with_gt=False)), None) is not None:
            return
    raise BadInput(f"no keyframe to evaluate in {', '.join(map(str, data))} ({len(paths)} sequence "
                   f"file{'s' if len(paths) != 1 else ''})",
                   "the files are empty or torn before their first keyframe; `edge-omen seq info FILE` says which")


def _curve(args: argparse.Namespace, data: list[Path], device: torch.device) -> int:
    from ..model.checkpoint import read_meta
    from ..train import curve

    runs = [curve.snapshot_paths(d) for d in args.snapshots]
    classes = list(args.classes) if args.classes else read_meta(runs[0][0]).classes
    rows = curve.continued([curve.score_snapshots(p, data, classes, nms_radius_m=args.nms_radius, device=device)
                            for p in runs])
    if args.out:
        atomic_write(args.out, curve.markdown_table(rows, classes))
    if args.curve:
        several = len(args.snapshots) > 1
        names = " + ".join(f"{d.parent.name}/{d.name}" if several else d.name for d in args.snapshots)
        curve.plot(rows, classes, args.curve, title=f"{names}: held-out {', '.join(classes)}")
    emit(args, {"snapshots": [str(d) for d in args.snapshots], "classes": classes, "rows": rows},
         lambda r: curve.markdown_table(r["rows"], classes))
    return 0


def _text(summary: dict[str, dict[str, float]]) -> str:
    cols = list(next(iter(summary.values())).keys())
    rows = [[c] + [f"{100 * v:.2f}" if v == v else "-" for v in r.values()] for c, r in summary.items()]
    return table(rows, ["class"] + cols)


def _pictures(out: Path, paths: list[Path], preds: dict[str, Any], classes: list[str], limit: int = 4,
              min_score: float = 0.3) -> list[str]:
    """Bird's-eye views (edge_omen.viz) of the middle keyframe of the first `limit` sequences: ground truth
    with its future, predictions above `min_score` with their top-3 modes."""
    from ..sequence.map_points import points_in_ego
    from ..viz.bev import draw_bev

    out.mkdir(parents=True, exist_ok=True)
    files = []
    for path in paths[:limit]:
        index = build_index(path, classes)
        i = len(index) // 2
        t = frame_targets(index, i, classes, 12, 1e9)
        boxes = [lab.box for lab in index.labels[i]]
        futures = {int(t.track_id[m]): (t.future[m][t.future_valid[m]].numpy() + np.asarray(boxes[m].center[:2]))
                   for m in range(len(boxes))}
        shown = [p for p in preds.get(index.meta.sequence_id, {}).get(index.timestamps_ns[i], []) if p.score >= min_score]
        lanes = None if index.maps[i] is None else points_in_ego(index.maps[i], index.poses[i], 60.0)
        img = draw_bev(boxes, shown, futures, title=f"{index.meta.sequence_id} keyframe {i}: score >= {min_score:g}",
                       map_points=lanes)
        target = out / f"{index.meta.sequence_id}_kf{i:03d}.png"
        write_picture(target, img)
        files.append(str(target))
    return files
