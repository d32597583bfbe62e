"""How much of mAP_f the motion head loses, at the detector's present quality. Prints one JSON line.

The model's detections are kept as they are (so detection AP is the same in every row) and only their
forecasts change:
* `model`: the motion head's K modes, as `edge-omen eval` scores them;
* `model_without_history`: the same model with every agent's history hidden from the motion head (its
  history attention sees the current frame only): how much the head uses the frames before;
* `constant_velocity`: every mode the box's own velocity carried forward (what the detector alone says);
* `stationary`: every mode standing still (the static profile's free share);
* `labelled_velocity`: constant velocity, with the velocity of the nearest labelled box of the detection's
  class within `--radius` m (what a perfect velocity estimate alone would give);
* `labelled_future`: every mode the labelled future of the nearest labelled box of the detection's class
  within `--radius` m (offset to the detection's centre; past the labels' end the last labelled position
  holds): about the ceiling a perfect motion head would reach on these detections. Not a strict one:
  near a sequence's end a GT future is cut short and av2 gives it a profile from the short part, while a
  prediction's profile comes from its whole horizon (metrics.md), so some of those agents miss whatever
  is forecast.
The gap between `model` and `labelled_future` is the motion head's; the gap between `labelled_future`
and detection AP is the detector's (boxes too far off, or moving objects missed).
`final_error` says what kind of gap it is: for detections of a moving labelled box (at least MOVING_M
over its complete 6 s future), the final-step error of the mode nearest that future, split along the
labelled path's direction at its end (how far the agent gets: speed) and across it (where it goes: the
road's shape, a turn), mean absolute metres, for the model's modes, the detected and the labelled velocity's;
and the along error apart for agents whose labelled speed falls, holds or rises by more than
SPEED_CHANGE_MPS over the future, with its signed mean (does the forecast overshoot a car that stops?).
`velocity_error`: the detected velocity against the nearest labelled box's, for boxes moving at least
MOVING_MPS, along and across the labelled velocity (m/s, with the along error's signed mean), for all
detections and apart for those whose track was already detected a keyframe before and those new in it.

    .venv/bin/python bench/forecast_ceiling.py [--model CKPT] [--data VAL | --sequences 12] [--classes car] [--radius 2]

Without --data it generates the base model's held-out folder (12 sequences of seed 2, bench/base_model.py;
`--sequences` fewer of them) in a temporary directory.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from base_model import VAL_DATA, generate  # noqa: E402
from edge_omen.metrics.evaluate import SequenceFrames, read_sequence  # noqa: E402
from edge_omen.prediction import Prediction  # noqa: E402

KEYFRAME_S = 0.5
MOVING_M = 2.0  # an agent that moves less over its future has no direction to split an error along
SPEED_CHANGE_MPS = 2.0  # a labelled speed change over the future beyond this: slowing or speeding up
MOVING_MPS = 1.0  # a labelled box slower than this has no direction to split a velocity error along


def constant_velocity(p: Prediction) -> Prediction:
    steps = KEYFRAME_S * np.arange(1, p.modes.shape[1] + 1)[:, None]  # (T, 1)
    path = np.asarray(p.center[:2]) + steps * np.asarray(p.velocity)  # (T, 2)
    return dataclasses.replace(p, modes=np.repeat(path[None], len(p.modes), 0).astype(np.float32))


def stationary(p: Prediction) -> Prediction:
    return dataclasses.replace(p, modes=np.broadcast_to(np.asarray(p.center[:2], np.float32), p.modes.shape).copy())


def _each(frames: dict[int, list[Prediction]], forecast: Callable[[Prediction], Prediction]
          ) -> dict[int, list[Prediction]]:
    return {t: [forecast(p) for p in preds] for t, preds in frames.items()}


def _nearest_label(p: Prediction, boxes: list, radius_m: float):  # noqa: ANN001, ANN202
    """The labelled box of p's class nearest to it within radius_m, or None."""
    near = [(float(np.hypot(*(np.asarray(b.center[:2]) - p.center[:2]))), i) for i, b in enumerate(boxes)
            if b.label == p.label]
    dist, i = min(near, default=(np.inf, -1))
    return boxes[i] if dist <= radius_m else None


def labelled_velocities(seq: SequenceFrames, frames: dict[int, list[Prediction]], radius_m: float
                        ) -> dict[int, list[Prediction]]:
    """Constant velocity with the nearest labelled box's velocity instead of the detected one (what a
    perfect velocity estimate alone would give); detections with no label near keep theirs."""
    boxes_at = dict(zip(seq.timestamps_ns, seq.boxes))
    out = {}
    for t, preds in frames.items():
        boxes = list(boxes_at[t] or ())
        labels = [_nearest_label(p, boxes, radius_m) for p in preds]
        out[t] = [constant_velocity(p if b is None else dataclasses.replace(p, velocity=b.velocity))
                  for p, b in zip(preds, labels)]
    return out


def labelled_futures(seq: SequenceFrames, frames: dict[int, list[Prediction]], radius_m: float
                     ) -> dict[int, list[Prediction]]:
    """`frames` (keyframe timestamp -> predictions) with every detection that has a labelled box of its
    class within radius_m given that box's labelled future as all its modes; the others unchanged."""
    index = {t: i for i, t in enumerate(seq.timestamps_ns)}
    tracks: dict[int, dict[int, np.ndarray]] = {}  # track id -> keyframe index -> map xyz
    for i, (pose, boxes) in enumerate(zip(seq.ego_poses, seq.boxes)):
        for b in boxes or ():
            tracks.setdefault(b.track_id, {})[i] = pose[:3, :3] @ np.asarray(b.center, float) + pose[:3, 3]
    out = {}
    for t, preds in frames.items():
        i = index[t]
        to_ego = np.linalg.inv(seq.ego_poses[i])
        boxes = list(seq.boxes[i] or ())
        new = []
        for p in preds:
            box = _nearest_label(p, boxes, radius_m)
            if box is None:
                new.append(p)
                continue
            track, last = tracks[box.track_id], np.asarray(box.center, float)
            path = []
            for s in range(1, p.modes.shape[1] + 1):
                if i + s in track:
                    last = to_ego[:3, :3] @ track[i + s] + to_ego[:3, 3]
                path.append(last[:2])
            path_xy = np.asarray(path) - np.asarray(box.center[:2]) + np.asarray(p.center[:2])  # (T, 2)
            new.append(dataclasses.replace(p, modes=np.repeat(path_xy[None], len(p.modes), 0).astype(np.float32)))
        out[t] = new
    return out


def _judged(detections: dict[int, list[Prediction]], truth: dict[int, list[Prediction]]):  # noqa: ANN202
    """(keyframe, index, labelled path (T, 2)) of every detection that `truth` (labelled_futures of the
    detections) gave a future moving at least MOVING_M, with a direction at its end."""
    for t, preds in detections.items():
        for i, (d, g) in enumerate(zip(preds, truth[t])):
            if g is d:  # no labelled box near: labelled_futures left it as it was
                continue
            path = g.modes[0]  # (T, 2)
            if np.hypot(*(path[-1] - np.asarray(d.center[:2]))) < MOVING_M:
                continue
            if np.hypot(*(path[-1] - path[-2])) < 1e-3:  # stopped at the end (or its labels ran out)
                continue
            yield t, i, path


def final_errors(detections: dict[int, list[Prediction]], truth: dict[int, list[Prediction]],
                 forecasts: dict[int, list[Prediction]]) -> list[tuple[float, float]]:
    """(along, across) final-step error in metres of the forecast's mode nearest the labelled future, for
    every detection _judged picks. `forecasts`: the same detections, in the same order, with the modes
    to judge."""
    out = []
    for t, i, path in _judged(detections, truth):
        p = forecasts[t][i]
        heading = path[-1] - path[-2]
        along_dir = heading / np.hypot(*heading)
        err = p.modes[:, -1] - path[-1]  # (K, 2)
        e = err[np.argmin(np.hypot(err[:, 0], err[:, 1]))]
        out.append((float(e @ along_dir), float(e[0] * -along_dir[1] + e[1] * along_dir[0])))
    return out


def speed_changes(detections: dict[int, list[Prediction]], truth: dict[int, list[Prediction]]) -> list[float]:
    """For the same agents as final_errors, in the same order: the labelled speed over the future's last
    step minus over its first (m/s): below 0 the agent slows (behind another, at a red light), above 0
    it speeds up (pulling away from a stop)."""
    out = []
    for t, i, path in _judged(detections, truth):
        first = np.hypot(*(path[0] - np.asarray(detections[t][i].center[:2]))) / KEYFRAME_S
        last = np.hypot(*(path[-1] - path[-2])) / KEYFRAME_S
        out.append(float(last - first))
    return out


def velocity_errors(seq: SequenceFrames, frames: dict[int, list[Prediction]], radius_m: float
                    ) -> list[tuple[float, float, bool]]:
    """(along, across, carried) error in m/s of the detected velocity against the nearest labelled box
    of its class within radius_m, for labelled boxes moving at least MOVING_MPS: along the labelled
    velocity (below 0: estimated too slow) and across it; carried: the detection's track id was also
    detected in the keyframe before (its box came through the instance bank), not new in this one."""
    boxes_at = dict(zip(seq.timestamps_ns, seq.boxes))
    out, before = [], set()
    for t in sorted(frames):
        preds, boxes = frames[t], list(boxes_at[t] or ())
        for p in preds:
            b = _nearest_label(p, boxes, radius_m)
            speed = 0.0 if b is None else float(np.hypot(*b.velocity))
            if speed < MOVING_MPS:
                continue
            u = np.asarray(b.velocity) / speed
            e = np.asarray(p.velocity) - np.asarray(b.velocity)
            out.append((float(e @ u), float(e[0] * -u[1] + e[1] * u[0]), p.track_id in before))
        before = {p.track_id for p in preds}
    return out


def velocity_summary(errors: list[tuple[float, float, bool]]) -> dict[str, object]:
    out: dict[str, object] = {}
    for name, pick in (("all", lambda c: True), ("carried", bool), ("new", lambda c: not c)):
        e = np.array([(a, x) for a, x, c in errors if pick(c)]).reshape(-1, 2)
        out[name] = {"detections": len(e)} | ({} if not len(e) else {
            "along_mps": round(float(np.abs(e[:, 0]).mean()), 3), "along_bias_mps": round(float(e[:, 0].mean()), 3),
            "across_mps": round(float(np.abs(e[:, 1]).mean()), 3)})
    return out


SPEED_CHANGE_GROUPS = (("slowing", -np.inf, -SPEED_CHANGE_MPS), ("steady", -SPEED_CHANGE_MPS, SPEED_CHANGE_MPS),
                       ("speeding_up", SPEED_CHANGE_MPS, np.inf))


def error_summary(errors: np.ndarray, dv: np.ndarray) -> dict[str, object]:
    """Mean absolute along / across error, and per group of labelled speed change the along error with
    its sign's mean (above 0: the forecast ends ahead of where the agent got)."""
    out: dict[str, object] = {"agents": len(errors), "along_m": round(float(np.abs(errors[:, 0]).mean()), 3),
                              "across_m": round(float(np.abs(errors[:, 1]).mean()), 3)}
    for name, lo, hi in SPEED_CHANGE_GROUPS:
        pick = (dv > lo) & (dv <= hi)
        e = errors[pick, 0]
        out[name] = {"agents": int(pick.sum()), "along_m": round(float(np.abs(e).mean()), 3) if len(e) else None,
                     "along_bias_m": round(float(e.mean()), 3) if len(e) else None}
    return out


@contextmanager
def history_hidden(model):  # noqa: ANN001, ANN201
    """The model's motion head sees no earlier frames: the instance bank reports every history slot empty.
    Yields a list that gets, per keyframe, the share of carried slots that had some history to hide."""
    import torch

    history, nt, shares = model.bank.history, model.cfg.num_temporal, []

    def empty(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        feature, anchor, valid = history(*args, **kwargs)
        shares.append(float(valid[:, :nt].any(dim=2).float().mean()))
        return feature, anchor, torch.zeros_like(valid)

    model.bank.history = empty
    try:
        yield shares
    finally:
        del model.bank.history  # the bound method again


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="default: the shipped base model")
    ap.add_argument("--data", type=Path, help="held-out sequences; default: generate the base model's")
    ap.add_argument("--sequences", type=int, default=VAL_DATA["sequences"], help="without --data: how many to generate")
    ap.add_argument("--classes", default="car")
    ap.add_argument("--radius", type=float, default=2.0, help="metres from a detection to its labelled box")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    import torch

    from edge_omen.model.checkpoint import load_checkpoint
    from edge_omen.model.shipped import base_model_path
    from edge_omen.sequence.find import find_sequences
    from edge_omen.train.evaluation import evaluate_model, predict_sequences

    torch.set_num_threads(args.threads)
    classes = args.classes.split(",")
    model_path = args.model or base_model_path()
    model = load_checkpoint(model_path)[0]
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = Path(tmp) / "val"
            generate(data, args.sequences, VAL_DATA["seed"])
        paths = find_sequences(data)
        t0 = time.monotonic()
        preds = predict_sequences(model, paths)
        predict_s = time.monotonic() - t0
        with history_hidden(model) as shares:
            without_history = predict_sequences(model, paths)
        seqs = {s.sequence_id: s for s in map(read_sequence, paths)}
        variants = {
            "model": preds,
            "model_without_history": without_history,
            "constant_velocity": {s: _each(f, constant_velocity) for s, f in preds.items()},
            "stationary": {s: _each(f, stationary) for s, f in preds.items()},
            "labelled_velocity": {s: labelled_velocities(seqs[s], f, args.radius) for s, f in preds.items()},
            "labelled_future": {s: labelled_futures(seqs[s], f, args.radius) for s, f in preds.items()},
        }
        out: dict[str, object] = {"bench": "forecast_ceiling", "checkpoint": str(model_path), "data": str(args.data or
                                  f"generated: {args.sequences} sequences of seed {VAL_DATA['seed']}"), "classes": classes}
        for name, variant in variants.items():
            summary = evaluate_model(model, paths, classes, predictions=variant).summary()
            row = summary["All"] if len(classes) > 1 else summary[classes[0]]
            out[name] = {k: round(v, 4) for k, v in row.items()}
        truth = variants["labelled_future"]
        dv = np.array([v for s in preds for v in speed_changes(preds[s], truth[s])])
        for name in ("model", "constant_velocity", "labelled_velocity"):
            split = np.array([e for s in preds for e in final_errors(preds[s], truth[s], variants[name][s])])
            out.setdefault("final_error", {})[name] = error_summary(split, dv)  # type: ignore[union-attr]
        out["velocity_error"] = velocity_summary([e for s in preds for e in velocity_errors(seqs[s], preds[s],
                                                                                             args.radius)])
    out["detection_AP"] = out["model"]["AP"]  # type: ignore[index]
    out["motion_head_share_of_ceiling"] = round(out["model"]["mAP_f"] / max(out["labelled_future"]["mAP_f"], 1e-9), 3)  # type: ignore[index]
    out["carried_slots_with_history"] = round(sum(shares) / max(len(shares), 1), 3)
    out["predict_s"] = round(predict_s, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    from one_line_errors import run_main  # bench/, beside this script

    run_main("forecast_ceiling", main)
