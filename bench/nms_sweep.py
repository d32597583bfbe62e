"""Which decode-time NMS radius a model should ship with, chosen on one folder and checked on another.
Prints one JSON line.

The bird's-eye circle NMS (model/inference.py) acts on the decoded detections only: the instance bank,
the tracks and the forecasts are what they are without it. So each folder is predicted once with NMS off
(and up to MAX_BEFORE detections a keyframe), and every radius is the same NMS and the decoder's cap of
DEFAULT_MAX_DETECTIONS applied afterwards, scored as `edge-omen eval` scores (per class: detection AP,
mAP_f, EPA, AMOTA). The radius is chosen on `--tune` by `--by` (default car AP) and reported on `--data`,
so the held-out figure is not the one it was chosen on.

    .venv/bin/python bench/nms_sweep.py [--model CKPT] [--tune DIR] [--data DIR] [--radii 0,1,1.5,2,2.5,3]

Without --tune / --data it generates 12 sequences of seed 3 (tuning) and the base model's held-out folder
(12 of seed 2, bench/base_model.py) in a temporary directory.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from base_model import VAL_DATA, generate  # noqa: E402
from one_line_errors import run_main  # noqa: E402
from edge_omen.metrics.evaluate import evaluate_sequences  # noqa: E402
from edge_omen.model.checkpoint import load_checkpoint  # noqa: E402
from edge_omen.model.inference import DEFAULT_MAX_DETECTIONS, circle_nms  # noqa: E402
from edge_omen.sequence.find import find_sequences  # noqa: E402
from edge_omen.train.evaluation import Predictions, predict_sequences  # noqa: E402

MODEL = Path(__file__).resolve().parent.parent / "edge_omen" / "model" / "weights" / "base_car.pt"
TUNE_DATA = {"sequences": 12, "seed": 3}
MAX_BEFORE = 400  # detections a keyframe before NMS: more than the 100 the decoder keeps after it


def with_nms(predictions: Predictions, radius_m: float) -> Predictions:
    """The decoder's NMS and cap, applied to detections decoded without them (best score first)."""
    out: Predictions = {}
    for seq, frames in predictions.items():
        out[seq] = {}
        for t, preds in frames.items():
            preds = sorted(preds, key=lambda p: -p.score)
            if radius_m > 0 and preds:
                keep = circle_nms(np.array([p.center[:2] for p in preds], dtype=np.float64),
                                  np.array([p.label for p in preds]), radius_m)
                preds = [p for p, k in zip(preds, keep) if k]
            out[seq][t] = preds[:DEFAULT_MAX_DETECTIONS]
    return out


def scores(paths: list[Path], predictions: Predictions, classes: list[str]) -> dict[str, dict[str, float]]:
    summary = evaluate_sequences(paths, predictions, classes=classes).summary()
    return {c: {k: round(float(v), 4) for k, v in summary[c].items() if isinstance(v, (int, float))} for c in classes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=MODEL)
    ap.add_argument("--tune", type=Path, help="sequences the radius is chosen on; default: generate 12 of seed 3")
    ap.add_argument("--data", type=Path, help="held-out sequences it is reported on; default: generate the base's")
    ap.add_argument("--radii", default="0,1,1.5,2,2.5,3", help="radii to try, metres (0: no NMS)")
    ap.add_argument("--by", default="AP", help="the score of the first class that chooses the radius")
    args = ap.parse_args()
    radii = [float(r) for r in args.radii.split(",")]
    model, _, _ = load_checkpoint(args.model)
    classes = list(model.classes)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        folders = {}
        for name, given, spec in (("tune", args.tune, TUNE_DATA), ("data", args.data, VAL_DATA)):
            folders[name] = given or Path(tmp) / name
            if given is None:
                generate(folders[name], spec["sequences"], spec["seed"])
        rows: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
        for name, folder in folders.items():
            paths = find_sequences([folder])
            raw = predict_sequences(model, paths, max_detections=MAX_BEFORE, nms_radius_m=0.0)
            rows[name] = {f"{r:g}": scores(paths, with_nms(raw, r), classes) for r in radii}
    by = classes[0]
    best = max(rows["tune"], key=lambda r: rows["tune"][r][by][args.by])
    shipped = f"{model.cfg.nms_radius_m:g}"
    print(json.dumps({"bench": "nms_sweep", "model": str(args.model), "shipped_radius_m": shipped,
                      "chosen_on_tune_by": f"{by} {args.by}", "best_radius_m": best,
                      "held_out": {"best": rows["data"][best][by], "shipped": rows["data"].get(shipped, {}).get(by)},
                      "rows": rows, "seconds": round(time.monotonic() - t0, 1)}))


if __name__ == "__main__":
    run_main("nms_sweep", main)
