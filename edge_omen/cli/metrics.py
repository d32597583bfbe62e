"""`edge-omen metrics`: score any tool's output from files in av2's layouts (docs/metrics.md)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from ..durable import atomic_write
from ..errors import BadInput
from ..metrics.classes import project_name
from ..metrics.detection import DetectionSettings
from ..metrics.epa import EpaSettings
from ..metrics.evaluate import evaluate, gt_layout, read_sequence
from ..metrics.forecast import ForecastSettings, forecast_map
from ..metrics.forgetting import AccuracyMatrix
from ..metrics.layout import load_ground_truth, load_json, load_predictions, to_jsonable
from ..metrics.profiles import PROFILES
from ..metrics.tables import accuracy_matrix_table, percent
from ..metrics.tracking import TrackingSettings
from .arguments import count, fraction, positive
from .output import add_json_flag, emit, table

NAME = "metrics"
AUDIENCE = "researcher"
HELP = "score forecasts, detections and tracks from files (mAP_f, EPA, AP, AMOTA, forgetting)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="metrics_command", required=True, metavar="SUBCOMMAND")

    f = s.add_parser("forecast", help="forecasting mAP_f, ADE and FDE with av2's semantics",
                     description="Forecasting mAP_f per class and motion profile, as av2 0.3.6 computes it. "
                                 "GT: {log_id: [frame, ...]}; predictions: {log_id: {timestamp_ns: [agent, ...]}}, "
                                 "both in a world-fixed frame (docs/metrics.md).")
    _io_flags(f)
    f.add_argument("--top-k", type=int, choices=(1, 5), default=5, help="modes considered (default 5)")
    f.add_argument("--horizon-steps", type=count, default=6, metavar="N",
                   help="future steps, 0.5 s apart (default 6 as av2; the paper's nuScenes setting is 12)")
    _forecast_flags(f)
    add_json_flag(f)
    f.set_defaults(func=cmd_forecast)

    r = s.add_parser("report", help="every metric: mAP_f, EPA, detection AP, AMOTA",
                     description="Every metric of docs/metrics.md on the same two files; predictions need "
                                 "a track_id for AMOTA.")
    _io_flags(r)
    r.add_argument("--classes", nargs="+", metavar="CLASS", help="the evaluated classes (default: all in the GT)")
    r.add_argument("--horizon-steps", type=count, default=12, metavar="N", help="forecast / EPA horizon (default 12)")
    _forecast_flags(r)
    r.add_argument("--epa-score-threshold", type=fraction, default=EpaSettings.score_threshold, metavar="S",
                   help=f"predictions with a score below S do not count for EPA (default {EpaSettings.score_threshold})")
    r.add_argument("--detection-range", type=positive, metavar="M",
                   help="one range for detection AP and AMOTA (default: the nuScenes range of each class)")
    add_json_flag(r)
    r.set_defaults(func=cmd_report)

    t = s.add_parser("gt", help="write the av2-layout GT of sequence files (map frame) for --gt",
                     description="The GT file `forecast` and `report` read, from the annotations of sequence "
                                 "files: every annotated box of every keyframe, in the map frame.")
    t.add_argument("sequences", nargs="+", type=Path, metavar="SEQ.mcap")
    t.add_argument("--out", type=Path, required=True, metavar="GT.json")
    add_json_flag(t)
    t.set_defaults(func=cmd_gt)

    g = s.add_parser("forgetting", help="the accuracy matrix and FPP from one report per step",
                     description="Reads `edge-omen metrics report --json` outputs, one per incremental step, "
                                 "in order, and prints the accuracy matrix (mAP_f per class after each step) "
                                 "and the forgetting (FPP) on the base classes.")
    g.add_argument("reports", nargs="+", type=Path, metavar="STEP.json")
    g.add_argument("--base", nargs="+", required=True, metavar="CLASS", help="the classes of the base step C^0")
    g.add_argument("--plot", type=Path, metavar="PNG", help="also draw the accuracy matrix")
    add_json_flag(g)
    g.set_defaults(func=cmd_forgetting)


def _io_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--gt", type=Path, required=True, metavar="GT.json", help="ground truth, av2 layout")
    p.add_argument("--pred", type=Path, required=True, metavar="PRED.json", help="predictions, av2 layout")


def _forecast_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scaling", choices=("horizon", "time"), default="horizon",
                   help="tolerance growth: j / N (default, av2's rule with N changed) or t_j / 3 s")
    p.add_argument("--max-range", type=positive, default=50.0, metavar="M", help="evaluation range (default 50 m)")
    p.add_argument("--prediction-profile-scalar", choices=("modes", "steps"), default="modes",
                   help="av2 classifies a prediction's profile with FORECAST_SCALAR[number of modes] "
                        "(default, av2's quirk) or at its number of steps")


def _settings(args: argparse.Namespace, top_k: int = 5) -> ForecastSettings:
    return ForecastSettings(top_k=top_k, horizon_steps=args.horizon_steps, scaling=args.scaling,
                            prediction_scalar=args.prediction_profile_scalar, max_range_m=args.max_range)


def cmd_forecast(args: argparse.Namespace) -> int:
    gt = load_ground_truth(load_json(args.gt, "ground truth file"), str(args.gt))
    preds = load_predictions(load_json(args.pred, "predictions file"), gt, str(args.pred))
    result = forecast_map(gt, preds, _settings(args, args.top_k)).to_dict()
    result["prediction_frames_ignored"] = preds.dropped_frames
    emit(args, result, _forecast_text)
    return 0


def _num(v: float | None, pct: bool = True) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return percent(v) if pct else f"{v:.3f}"


def _forecast_text(r: dict[str, Any]) -> str:
    rows = []
    for c, profiles in r["cells"].items():
        for p in PROFILES:
            cell = profiles[p]
            rows.append([f"{c} ({project_name(c)})" if project_name(c) != c else c, p, cell["num_gt"],
                         _num(cell["mAP_F"]), _num(cell["ADE"], False), _num(cell["FDE"], False)])
    lines = [f"mAP_f: {r['settings']['description']}",
             f"{r['num_gt_frames']} frames evaluated, {r['num_predictions']} predictions in range"
             + (f", {r['prediction_frames_ignored']} prediction frames without GT ignored"
                if r.get("prediction_frames_ignored") else ""),
             table(rows, ["class", "profile", "GT", "AP_f %", "ADE m", "FDE m"]), ""]
    paper, av2 = r["paper"], r["av2"]
    lines.append("paper style: mAP_f " + _num(paper["mAP_f"]) + " %  ("
                 + ", ".join(f"{p} {_num(v)}" for p, v in paper["per_profile"].items()) + ")")
    lines.append(f"av2 style:   mAP_F {_num(av2['mAP_F'])} %, ADE {_num(av2['ADE'], False)} m, "
                 f"FDE {_num(av2['FDE'], False)} m")
    lines += r.get("notes", [])
    return "\n".join(lines)


def cmd_report(args: argparse.Namespace) -> int:
    det = DetectionSettings(max_range_m=args.detection_range)
    report = evaluate(load_json(args.gt, "ground truth file"), load_json(args.pred, "predictions file"),
                      args.classes, _settings(args),
                      EpaSettings(horizon_steps=args.horizon_steps, score_threshold=args.epa_score_threshold),
                      det, TrackingSettings(max_range_m=args.detection_range))
    emit(args, report.to_dict(), lambda _: report.markdown())
    return 0


def cmd_gt(args: argparse.Namespace) -> int:
    layout = gt_layout([read_sequence(p) for p in args.sequences])
    atomic_write(args.out, json.dumps(to_jsonable(layout)) + "\n")
    result = {"out": str(args.out), "sequences": len(layout), "frames": sum(len(f) for f in layout.values()),
              "boxes": sum(len(fr["track_id"]) for f in layout.values() for fr in f)}
    emit(args, result, lambda r: f"{r['sequences']} sequences, {r['frames']} frames, {r['boxes']} boxes -> {r['out']}")
    return 0


def cmd_forgetting(args: argparse.Namespace) -> int:
    per_step, learned = [], []
    for path in args.reports:
        d = load_json(path, "report file")
        try:
            summary = {c: row["mAP_f"] for c, row in d["summary"].items() if c != "All"}
            learned.append(d["classes"])
        except (KeyError, TypeError, AttributeError):
            raise BadInput(f"{path}: not an `edge-omen metrics report --json` output (needs summary.*.mAP_f "
                           "and classes)") from None
        bad = {c: v for c, v in summary.items() if v is not None and (isinstance(v, bool) or not isinstance(
            v, (int, float)) or not 0.0 <= v <= 1.0)}  # NaN fails the range too
        if bad:
            raise BadInput(f"{path}: mAP_f of {', '.join(bad)} is {next(iter(bad.values()))!r}, not a number in [0, 1]",
                           "give reports written by `edge-omen metrics report --json`")
        if not isinstance(learned[-1], list) or not all(isinstance(c, str) for c in learned[-1]):
            raise BadInput(f"{path}: classes is {learned[-1]!r}, not a list of class names",
                           "give reports written by `edge-omen metrics report --json`")
        per_step.append({c: math.nan if v is None else float(v) for c, v in summary.items()})
    m = AccuracyMatrix.from_steps(per_step, [p.stem for p in args.reports], learned)
    fpp = m.fpp(args.base)
    if args.plot:
        from ..viz.accuracy_matrix import write_accuracy_matrix

        write_accuracy_matrix(m, args.plot, base_classes=args.base)
    result = m.to_dict() | {"base_classes": args.base, "FPP": fpp,
                            "plot": str(args.plot) if args.plot else None}
    emit(args, result, lambda _: accuracy_matrix_table(m, args.base))
    return 0
