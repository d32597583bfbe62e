"""`edge-omen predict`: run a trained model over one sequence; write its forecasts in av2's layout."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..durable import atomic_write, check_target
from ..model.checkpoint import load_checkpoint
from ..model.inference import DEFAULT_MAX_DETECTIONS, DEFAULT_MIN_SCORE
from ..train.evaluation import predict_sequences
from .arguments import add_device_flag, count, fraction
from .output import add_json_flag, emit

NAME = "predict"
AUDIENCE = "researcher"
HELP = "detect, track and forecast on a sequence with a trained model (av2 prediction layout)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    p.add_argument("--model", type=Path, required=True, metavar="CKPT")
    p.add_argument("--sequence", type=Path, required=True, metavar="FILE")
    p.add_argument("--out", type=Path, metavar="PRED.json",
                   help="predictions as {log_id: {timestamp_ns: [agent, ...]}} in the map frame (av2 layout)")
    p.add_argument("--min-score", type=fraction, default=DEFAULT_MIN_SCORE, help="lowest detection score written")
    p.add_argument("--max-detections", type=count, default=DEFAULT_MAX_DETECTIONS, help="per keyframe")
    p.add_argument("--threads", type=count, default=2, help="torch threads")
    add_device_flag(p, "the model runs")
    add_json_flag(p)
    p.set_defaults(func=cmd_predict)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def cmd_predict(args: argparse.Namespace) -> int:
    import torch

    from ..metrics.evaluate import prediction_layout, read_sequence
    from ..train.device import resolve_device

    torch.set_num_threads(max(1, args.threads))
    device = resolve_device(args.device)
    if args.out:
        check_target(args.out)
    model, meta, _ = load_checkpoint(args.model)
    model.to(device)
    preds = predict_sequences(model, [args.sequence], args.min_score, args.max_detections)
    frames = read_sequence(args.sequence)
    layout = prediction_layout([frames], preds, model.cfg.future_steps)
    if args.out:
        atomic_write(args.out, json.dumps(_jsonable(layout)) + "\n")
    n = sum(len(v) for f in preds.values() for v in f.values())
    result = {"sequence": str(args.sequence), "sequence_id": frames.sequence_id, "keyframes": len(frames.timestamps_ns),
              "detections": n, "classes": model.classes, "model_sim_version": meta.sim_version,
              "out": str(args.out) if args.out else None}
    emit(args, result, lambda r: f"{r['keyframes']} keyframes, {r['detections']} detections"
                                 + (f" -> {r['out']}" if r["out"] else ""))
    return 0
