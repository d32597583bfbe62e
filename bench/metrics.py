"""Speed of the metrics on a synthetic evaluation set. Prints one JSON line.

Builds `--logs` logs of `--frames` keyframes with `--agents` tracks each (cars, pedestrians, trucks,
straight, turning and standing), predictions with 6 modes of `--horizon` steps plus false positives,
in av2's layouts; then times loading, mAP_f (top-5), EPA, detection AP and AMOTA. Where av2 is
importable (a throwaway venv, see tests/metrics/make_av2_golden.py), av2's own `evaluate` is timed on
the same data in the same run and the ratio printed, with the largest mAP_F difference between the two.

    .venv/bin/python bench/metrics.py [--logs 50 --frames 40 --agents 30 --horizon 12]
    /tmp/av2env/bin/python bench/metrics.py --horizon 6          # also runs av2 (repo on sys.path)
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from edge_omen.metrics.detection import detection_ap  # noqa: E402
from edge_omen.metrics.epa import EpaSettings, epa  # noqa: E402
from edge_omen.metrics.forecast import ForecastSettings, forecast_map  # noqa: E402
from edge_omen.metrics.layout import load_ground_truth, load_predictions  # noqa: E402
from edge_omen.metrics.tracking import amota  # noqa: E402

CLASSES = ("REGULAR_VEHICLE", "PEDESTRIAN", "TRUCK")
T0 = 1_600_000_000_000_000_000


def build(logs: int, frames: int, agents: int, horizon: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    gt, pred = {}, {}
    n_steps = frames + horizon + 1
    for lg in range(logs):
        ego = np.cumsum(np.tile([1.5, 0.2], (n_steps, 1)), axis=0)
        cat = rng.integers(0, len(CLASSES), agents)
        speed = np.where(rng.random(agents) < 0.4, 0.0, rng.uniform(1, 10, agents)) * np.where(cat == 1, 0.2, 1.0)
        heading = rng.uniform(-np.pi, np.pi, agents)
        turn = np.where(rng.random(agents) < 0.3, rng.normal(0, 0.5, agents), 0.0)
        th = heading[None] + 0.5 * np.arange(n_steps)[:, None] * turn[None]  # (S, A)
        step = 0.5 * speed[None, :, None] * np.stack([np.cos(th), np.sin(th)], -1)
        pos = rng.uniform(-40, 40, (agents, 2))[None] + np.cumsum(step, axis=0) + ego[:1, None]  # (S, A, 2)
        start = rng.integers(0, frames // 2, agents)
        end = np.minimum(frames, start + rng.integers(4, frames, agents))
        g_frames, p_frames = [], {}
        for t in range(frames):
            alive = np.flatnonzero((start <= t) & (t < end))
            xy = pos[t, alive]
            g_frames.append({"timestamp_ns": T0 + t * 500_000_000, "track_id": alive.tolist(),
                             "name": [CLASSES[c] for c in cat[alive]],
                             "translation_m": np.concatenate([xy, np.zeros((len(alive), 1))], 1),
                             "ego_translation_m": np.tile(np.append(ego[t], 0), (len(alive), 1)),
                             "size": np.ones((len(alive), 3)), "yaw": np.zeros(len(alive)),
                             "velocity_m_per_s": np.zeros((len(alive), 3)), "label": np.zeros(len(alive))})
            agents_t = []
            for a in alive[rng.random(len(alive)) < 0.9]:
                cur = pos[t, a] + rng.normal(0, 0.4, 2)
                fut = pos[t + 1: t + 1 + horizon, a]
                modes = fut[None] + rng.normal(0, 1.0, (6, 1, 2)) * np.linspace(0.2, 2, horizon)[None, :, None]
                agents_t.append({"current_translation_m": cur, "prediction_m": modes,
                                 "score": np.sort(rng.dirichlet(np.ones(6)))[::-1],
                                 "detection_score": float(rng.uniform(0.2, 1)), "name": CLASSES[cat[a]],
                                 "track_id": int(a)})
            for k in range(int(rng.poisson(5))):
                cur = ego[t] + rng.uniform(-45, 45, 2)
                agents_t.append({"current_translation_m": cur, "prediction_m": cur + rng.normal(0, 2, (6, horizon, 2)),
                                 "score": np.full(6, 1 / 6), "detection_score": float(rng.uniform(0, 0.6)),
                                 "name": CLASSES[rng.integers(0, 3)], "track_id": 10_000 + 100 * t + k})
            p_frames[T0 + t * 500_000_000] = agents_t
        gt[f"log-{lg}"] = g_frames
        pred[f"log-{lg}"] = p_frames
    return gt, pred


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=50)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--agents", type=int, default=30)
    ap.add_argument("--horizon", type=int, default=12)
    args = ap.parse_args()
    gt_obj, pred_obj = build(args.logs, args.frames, args.agents, args.horizon)
    (gt, preds), t_load = timed(lambda: (lambda g: (g, load_predictions(pred_obj, g)))(load_ground_truth(gt_obj)))
    settings = ForecastSettings(top_k=5, horizon_steps=args.horizon)
    res, t_map = timed(lambda: forecast_map(gt, preds, settings))
    _, t_epa = timed(lambda: epa(gt, preds, EpaSettings(horizon_steps=args.horizon)))
    _, t_det = timed(lambda: detection_ap(gt, preds))
    _, t_trk = timed(lambda: amota(gt, preds))
    out = {"bench": "metrics", "frames": gt.num_frames, "gt_boxes": int(len(gt.box_frame)), "predictions": len(preds),
           "horizon_steps": args.horizon, "load_s": round(t_load, 3), "mAP_f_s": round(t_map, 3),
           "epa_s": round(t_epa, 3), "detection_s": round(t_det, 3), "amota_s": round(t_trk, 3),
           "mAP_f_frames_per_s": round(gt.num_frames / t_map)}
    try:
        from av2.evaluation.forecasting import constants
        from av2.evaluation.forecasting import eval as av2_eval
    except ImportError:
        out["av2"] = "not installed"
    else:
        constants.NUM_DECIMALS = 12
        constants.NUM_TIMESTEPS = args.horizon
        constants.FORECAST_SCALAR = np.linspace(0, 1, args.horizon + 1)
        g = {lg: [dict(f, track_id=np.array(f["track_id"]), name=np.array(f["name"], dtype=object)) for f in frs]
             for lg, frs in gt_obj.items()}
        p = {lg: {ts: [{k: v for k, v in a.items() if k != "track_id"} for a in ags] for ts, ags in frs.items()}
             for lg, frs in pred_obj.items()}
        av2_res, t_av2 = timed(lambda: av2_eval.evaluate(copy.deepcopy(p), copy.deepcopy(g), 5, 50, None))
        diff = max(abs(av2_res[pr][c]["mAP_F"] - res.cells[c][pr].mAP_F) for c in CLASSES for pr in av2_res
                   if not math.isnan(av2_res[pr][c]["mAP_F"]))
        out.update({"av2_mAP_f_s": round(t_av2, 3), "speedup_vs_av2": round(t_av2 / t_map, 1),
                    "max_abs_mAP_F_difference": diff})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
