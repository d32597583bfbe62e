"""Draw docs/metrics_bev.png: a simulated keyframe with its ground truth and a perturbed "prediction",
and score the same kind of prediction over the whole sequence (the numbers docs/metrics.md quotes).

    .venv/bin/python tests/metrics/make_bev_example.py [--seed 11] [--out docs/metrics_bev.png]

The "prediction" is the ground truth disturbed the way a model errs: centres off by ~0.4 m, sizes and
headings a little wrong, the true future as the best mode only some of the time (else ranked 2nd or
3rd), wrong alternative modes, one missed agent per keyframe, one false positive, scores random.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from edge_omen import geometry
from edge_omen.durable import atomic_write
from edge_omen.metrics.evaluate import evaluate_sequences, read_sequence
from edge_omen.prediction import Prediction
from edge_omen.sim.generate import DatasetSpec, generate_sequence
from edge_omen.sim.rig import preset
from edge_omen.viz.bev import draw_bev

HORIZON = 12
ROOT = Path(__file__).resolve().parents[2]


def true_futures(seq, i: int) -> dict[int, np.ndarray]:
    """track id -> (L, 2) future centres in keyframe i's ego frame (L <= HORIZON)."""
    inv = geometry.invert(seq.ego_poses[i])
    out: dict[int, list[np.ndarray]] = {b.track_id: [] for b in seq.boxes[i] or ()}
    for j in range(i + 1, min(i + 1 + HORIZON, len(seq.boxes))):
        now = {b.track_id: b for b in seq.boxes[j] or ()}
        for tid, fut in out.items():
            if len(fut) == j - i - 1 and tid in now:
                fut.append(geometry.transform(inv, geometry.transform(seq.ego_poses[j], np.array(now[tid].center)))[:2])
    return {k: np.array(v).reshape(-1, 2) for k, v in out.items()}


def perturbed(seq, i: int, rng: np.random.Generator, k: int = 6) -> list[Prediction]:
    futures = true_futures(seq, i)
    boxes = list(seq.boxes[i] or ())
    preds = []
    miss = rng.integers(0, len(boxes)) if boxes else -1
    for n, b in enumerate(boxes):
        if n == miss:
            continue
        fut = futures[b.track_id]
        vel = np.array(b.velocity)
        # extend the known future with the box velocity up to the horizon
        ext = [fut[-1] if len(fut) else np.array(b.center[:2])]
        while len(fut) + len(ext) - 1 < HORIZON:
            ext.append(ext[-1] + 0.5 * vel)
        full = np.concatenate([fut, np.array(ext[1:]).reshape(-1, 2)]).reshape(HORIZON, 2)
        growth = np.linspace(0.2, 1.5, HORIZON)[:, None]
        good = full + rng.normal(0, 0.3, full.shape) * growth
        centre = np.array(b.center) + np.append(rng.normal(0, 0.4, 2), 0.0)
        others = []
        for _ in range(k - 1):
            ang = rng.normal(0, 0.5)
            rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
            step = rot @ (vel * rng.uniform(0.4, 1.3))
            others.append(centre[:2] + 0.5 * np.arange(1, HORIZON + 1)[:, None] * step)
        rank = int(rng.choice([0, 0, 1, 2]))
        modes = others[:rank] + [good] + others[rank:]
        preds.append(Prediction(b.track_id, b.label, float(rng.uniform(0.35, 0.95)), tuple(centre),
                                tuple(np.array(b.size) * rng.uniform(0.9, 1.1, 3)), b.yaw + rng.normal(0, 0.08),
                                tuple(vel), np.array(modes), np.sort(rng.dirichlet(np.ones(k)))[::-1]))
    fp = np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), 0.8])
    preds.append(Prediction(9999, "car", float(rng.uniform(0.3, 0.6)), tuple(fp), (4.5, 1.9, 1.6), 0.0, (0.0, 0.0),
                            np.tile(fp[:2], (k, HORIZON, 1)), np.full(k, 1 / k)))
    return preds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "metrics_bev.png")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "seq.mcap"
        spec = DatasetSpec(out=Path(tmp), sequences=1, seed=args.seed, preset=preset("tiny"), keyframes=30)
        generate_sequence(path, spec, 0)
        seq = read_sequence(path)
        preds = {seq.sequence_id: {t: perturbed(seq, i, rng) for i, t in enumerate(seq.timestamps_ns)}}
        classes = sorted({b.label for bs in seq.boxes for b in bs or ()})
        report = evaluate_sequences([seq], preds, classes=classes)
    # the keyframe with the most boxes within 40 m that still has 12 future keyframes
    near = [sum(1 for b in seq.boxes[i] or () if max(abs(b.center[0]), abs(b.center[1])) < 40)
            for i in range(len(seq.boxes) - HORIZON)]
    i = int(np.argmax(near))
    t = seq.timestamps_ns[i]
    img = draw_bev(seq.boxes[i] or (), preds[seq.sequence_id][t], true_futures(seq, i), range_m=40.0, size_px=720,
                   modes=3, title=f"simulated keyframe {i}: GT (filled, dotted futures) and a perturbed prediction")
    ok, png = cv2.imencode(".png", img)
    assert ok
    atomic_write(args.out, png.tobytes())
    summary = report.summary()
    print(json.dumps({"png": str(args.out), "sequence": seq.sequence_id, "keyframe": i, "classes": classes,
                      "summary": {c: {k: (None if v != v else round(v, 4)) for k, v in r.items()}
                                  for c, r in summary.items()}}))
    print(report.markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
