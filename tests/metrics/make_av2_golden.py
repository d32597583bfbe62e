"""Generate the forecasting golden cases: inputs in av2's layouts and av2 0.3.6's own results.

Runs only where av2 is installed (it is not a project dependency), e.g.

    python3 -m venv /tmp/av2env
    /tmp/av2env/bin/pip install --no-deps av2==0.3.6
    /tmp/av2env/bin/pip install numpy scipy pandas pyarrow numba click joblib tqdm universal-pathlib \
        pillow matplotlib opencv-python-headless
    /tmp/av2env/bin/python tests/metrics/make_av2_golden.py          # writes tests/metrics/golden/*.json

Each case is a small world (tracks with straight, turning, accelerating, stopping motion; an ego that
drives) turned into GT frames and into predictions with detection noise, several modes, false positives,
class confusion and missed detections, plus hand-written cases for the corner rules. av2's `evaluate` is
called as the challenge calls it, with two changes that keep its semantics: `NUM_DECIMALS` is raised so
the fixtures keep full precision, and for the 12-step cases `NUM_TIMESTEPS` / `FORECAST_SCALAR` are
patched (linspace(0, 1, 13) for horizon scaling, linspace(0, 2, 13) for the time-based rule).
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np

from av2.evaluation.forecasting import constants
from av2.evaluation.forecasting import eval as av2_eval

OUT = Path(__file__).parent / "golden"
CATS = ("REGULAR_VEHICLE", "PEDESTRIAN", "BICYCLIST", "BUS", "TRUCK", "WHEELED_RIDER")
PROJECT = {"REGULAR_VEHICLE": "car", "PEDESTRIAN": "pedestrian", "TRUCK": "truck", "BUS": "bus",
           "WHEELED_RIDER": "e-scooter"}
START_NS = 315_966_000_000_000_000
_FP_IDS = itertools.count(10_000)


def r(x: np.ndarray | float, nd: int = 3):
    return np.round(np.asarray(x, dtype=np.float64), nd).tolist()


# ---------------------------------------------------------------------------------------------- world


class Track:
    def __init__(self, tid, cat, start, length, xy, heading, speed, turn=0.0, accel=0.0, gaps=()):
        self.tid, self.cat, self.start, self.length = tid, cat, start, length
        self.gaps = set(gaps)
        pos, th, sp = np.array(xy, float), heading, speed
        self.pos = []
        for _ in range(length + 14):  # a few extra steps to draw predicted futures from
            self.pos.append(pos.copy())
            th += turn * 0.5
            sp = max(0.0, sp + accel * 0.5)
            pos = pos + sp * 0.5 * np.array([math.cos(th), math.sin(th)])
        self.pos = np.array(self.pos)

    def alive(self, t):
        return self.start <= t < self.start + self.length and t not in self.gaps

    def at(self, t):
        return self.pos[t - self.start]


class World:
    def __init__(self, n_frames, ego_speed=3.0, ego_xy=(10.0, 20.0), ego_heading=0.3):
        self.n = n_frames
        self.tracks: list[Track] = []
        d = np.array([math.cos(ego_heading), math.sin(ego_heading)])
        self.ego = [np.array(ego_xy) + ego_speed * 0.5 * t * d for t in range(n_frames)]
        self.empty = set()

    def add(self, *a, **k):
        self.tracks.append(Track(len(self.tracks) + 1, *a, **k))
        return self.tracks[-1]

    def gt_log(self, name_map=None, str_ids=False, full=False):
        frames = []
        for t in range(self.n):
            alive = [tr for tr in self.tracks if tr.alive(t) and t not in self.empty]
            n = len(alive)
            xy = np.array([tr.at(t) for tr in alive]).reshape(n, 2)
            fr = {
                "timestamp_ns": START_NS + t * 500_000_000,
                "track_id": [f"trk-{tr.tid}" if str_ids else tr.tid for tr in alive],
                "name": [name_map.get(tr.cat, tr.cat) if name_map else tr.cat for tr in alive],
                "translation_m": r(np.concatenate([xy, np.full((n, 1), 0.8)], axis=1)),
                "ego_translation_m": r(np.tile(np.append(self.ego[t], 0.0), (n, 1))),
            }
            if full:  # the fields av2 carries but does not use; filled in for av2 when absent
                fr.update({"size": [[4.5, 1.9, 1.6]] * n, "yaw": [0.0] * n,
                           "velocity_m_per_s": [[0.0, 0.0, 0.0]] * n,
                           "label": [CATS.index(tr.cat) if tr.cat in CATS else 0 for tr in alive]})
            frames.append(fr)
        return frames


def predict(world, rng, k=6, steps=6, p_detect=0.9, noise=0.3, fp_rate=1.0, confuse=0.05,
            good_rank=None, score_decimals=2, mode_spread=2.0):
    """Predictions for every frame of a world: {timestamp_ns: [agent, ...]}."""
    out = {}
    for t in range(world.n):
        agents = []
        for tr in world.tracks:
            if not tr.alive(t) or t in world.empty or rng.random() > p_detect:
                continue
            cur = tr.at(t) + rng.normal(0, noise, 2)
            idx = t - tr.start
            true_fut = tr.pos[idx + 1: idx + 1 + steps]
            vel = (tr.pos[idx + 1] - tr.pos[idx]) / 0.5
            modes = []
            for m in range(k):
                if m == 0:
                    modes.append(true_fut + rng.normal(0, noise, (steps, 2)) * np.linspace(0.3, 1.5, steps)[:, None])
                else:
                    ang = rng.normal(0, 0.4)
                    rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
                    sc = rng.uniform(0.3, 1.4)
                    lin = cur + np.arange(1, steps + 1)[:, None] * 0.5 * (rot @ vel) * sc
                    modes.append(lin + rng.normal(0, mode_spread * 0.2, (steps, 2)))
            modes = np.array(modes)
            scores = np.sort(rng.dirichlet(np.ones(k)))[::-1]
            gr = rng.integers(0, k) if good_rank is None else min(good_rank, k - 1)
            order = list(range(1, k))
            order.insert(gr, 0)  # the good mode sits at rank gr
            modes = modes[order]
            cat = tr.cat
            if rng.random() < confuse:
                cat = CATS[rng.integers(0, len(CATS))]
            agents.append(agent(cur, modes, scores, round(float(rng.uniform(0.05, 1.0)), score_decimals), cat,
                                tr.tid))
        for _ in range(rng.poisson(fp_rate)):
            cur = world.ego[t] + rng.uniform(-45, 45, 2)
            moving = rng.random() < 0.5
            v = rng.normal(0, 3, 2) if moving else np.zeros(2)
            base = cur + np.arange(1, steps + 1)[:, None] * 0.5 * v
            modes = np.array([base + rng.normal(0, 0.5, (steps, 2)) for _ in range(k)])
            scores = np.sort(rng.dirichlet(np.ones(k)))[::-1]
            agents.append(agent(cur, modes, scores, round(float(rng.uniform(0.0, 0.6)), score_decimals),
                                CATS[rng.integers(0, len(CATS))], next(_FP_IDS)))
        out[START_NS + t * 500_000_000] = agents
    return out


def agent(cur, modes, scores, det, cat, tid=None):
    a = {"current_translation_m": r(cur, 2), "prediction_m": r(modes, 2), "score": r(scores, 3),
         "detection_score": det, "name": cat}
    if tid is not None:
        a["track_id"] = tid
    return a


# ---------------------------------------------------------------------------------------------- av2


def run_av2(gt, pred, top_k, steps, scaling):
    constants.NUM_DECIMALS = 12
    constants.NUM_TIMESTEPS = steps
    stop = 1.0 if scaling == "horizon" else steps * 0.5 / 3.0
    constants.FORECAST_SCALAR = np.linspace(0, stop, steps + 1)
    gt_np = {}
    for log, frames in gt.items():
        out = []
        for fr in frames:
            n = len(fr["translation_m"])
            d = {}
            for key, v in fr.items():
                if key == "timestamp_ns":
                    d[key] = int(v)
                elif key in ("track_id", "name"):
                    d[key] = np.array(v, dtype=object)
                elif key == "ego_frame_translation_m":
                    continue  # edge-omen's extension; av2 indexes every array in a frame
                else:
                    shape = {"translation_m": (n, 3), "size": (n, 3), "velocity_m_per_s": (n, 3),
                             "ego_translation_m": (n, 3)}.get(key, (n,))
                    d[key] = np.array(v, dtype=float).reshape(shape)
            defaults = {"size": np.tile([4.5, 1.9, 1.6], (n, 1)), "yaw": np.zeros(n),
                        "velocity_m_per_s": np.zeros((n, 3)), "label": np.zeros(n)}
            for key, v in defaults.items():
                d.setdefault(key, v)
            out.append(d)
        gt_np[log] = out
    pred_np = {}
    for log, frames in pred.items():
        pred_np[log] = {}
        for ts, agents in frames.items():
            pred_np[log][int(ts)] = [{
                "current_translation_m": np.array(a["current_translation_m"], float)[:2],
                "prediction_m": np.array(a["prediction_m"], float),
                "score": np.array(a["score"], float),
                "detection_score": float(a["detection_score"]),
                "name": canonical_av2(a["name"]),
            } for a in agents]
    for log, frames in gt_np.items():  # av2 needs every GT timestamp (and log) in the predictions
        for fr in frames:
            fr["name"] = np.array([canonical_av2(x) for x in fr["name"]], dtype=object)
            pred_np.setdefault(log, {}).setdefault(fr["timestamp_ns"], [])
    res = av2_eval.evaluate(copy.deepcopy(pred_np), copy.deepcopy(gt_np), top_k, 50, None)
    vals = [m for prof in res.values() for m in prof.values()]
    res_mean = {k: float(np.nanmean([m[k] for m in vals])) if not all(np.isnan(m[k]) for m in vals) else None
                for k in ("mAP_F", "ADE", "FDE")}
    return res, res_mean


def canonical_av2(name):
    inv = {v: k for k, v in PROJECT.items()}
    return inv.get(name, name)


def jnum(v):
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def write_case(name, desc, gt, pred, top_k=5, steps=6, scaling="horizon"):
    res, mean = run_av2(gt, pred, top_k, steps, scaling)
    present = set()
    for frames in gt.values():
        for fr in frames:
            present |= {canonical_av2(x) for x in fr["name"]}
    for frames in pred.values():
        for agents in frames.values():
            present |= {canonical_av2(a["name"]) for a in agents}
    cells = {c: {p: {k: jnum(res[p][c][k]) for k in ("mAP_F", "ADE", "FDE")} for p in res}
             for c in sorted(present)}
    absent = [c for c in constants.AV2_CATEGORIES if c not in present]
    assert all(math.isnan(res[p][c]["mAP_F"]) for c in absent for p in res), name
    case = {"name": name, "description": desc,
            "settings": {"top_k": top_k, "horizon_steps": steps, "scaling": scaling, "max_range_m": 50},
            "gt": gt, "pred": {log: {str(ts): a for ts, a in fr.items()} for log, fr in pred.items()},
            "av2": {"cells": cells, "mean": mean}}
    path = OUT / f"{name}.json"
    path.write_text(json.dumps(case, separators=(",", ":")) + "\n")
    return path


# ---------------------------------------------------------------------------------------------- cases


def random_world(rng, n_frames, n_tracks, cats=CATS, turn_share=0.3, gaps=False, static_share=0.3):
    w = World(n_frames, ego_speed=float(rng.uniform(0, 6)))
    for _ in range(n_tracks):
        cat = cats[rng.integers(0, len(cats))]
        start = int(rng.integers(0, max(1, n_frames - 3)))
        length = int(rng.integers(2, n_frames - start + 1))
        xy = w.ego[start] + rng.uniform(-40, 40, 2)
        u = rng.random()
        speed = 0.0 if u < static_share else float(rng.uniform(0.5, 9.0 if cat != "PEDESTRIAN" else 2.0))
        turn = float(rng.normal(0, 0.7)) if rng.random() < turn_share else 0.0
        accel = float(rng.normal(0, 1.0)) if rng.random() < 0.3 else 0.0
        g = (int(rng.integers(start + 1, start + length)),) if gaps and length > 3 and rng.random() < 0.3 else ()
        w.add(cat, start, length, xy, float(rng.uniform(-math.pi, math.pi)), speed, turn, accel, gaps=g)
    return w


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    for old in OUT.glob("*.json"):
        old.unlink()
    written = []

    def case(name, desc, gt, pred, **kw):
        try:
            written.append(write_case(name, desc, gt, pred, **kw))
        except IndexError as e:  # av2 crashes when every agent of a frame is out of range
            print(f"skipped {name}: av2 raised IndexError ({e})")

    # --- hand-written corner cases ----------------------------------------------------------------
    w = World(7, ego_speed=0.0)
    w.add("REGULAR_VEHICLE", 0, 7, (20, 20), 0.0, 5.0)
    fut = lambda tr, t, n=6: tr.pos[t - tr.start + 1: t - tr.start + 1 + n]  # noqa: E731
    tr = w.tracks[0]
    pred = {START_NS + t * 500_000_000: [agent(tr.at(t), np.stack([fut(tr, t)] * 6), np.linspace(.3, .1, 6), .9,
                                               "REGULAR_VEHICLE", 1)] for t in range(7)}
    case("01_perfect_linear_car", "one car at constant speed, perfect forecasts", {"log-a": w.gt_log(full=True)},
         {"log-a": pred})
    case("02_perfect_linear_car_top1", "the same, top-1", {"log-a": w.gt_log()}, {"log-a": pred}, top_k=1)

    # equal detection scores: later index first; two preds near one GT
    w = World(3, ego_speed=0.0)
    a = w.add("REGULAR_VEHICLE", 0, 3, (20, 20), 0.0, 0.0)
    b = w.add("REGULAR_VEHICLE", 0, 3, (21.2, 20), 0.0, 0.0)
    pred = {}
    for t in range(3):
        good = np.stack([fut(a, t, 6)] * 6) if len(fut(a, t, 6)) == 6 else np.stack([np.tile(a.at(t), (6, 1))] * 6)
        bad = good + 5.0
        pred[START_NS + t * 500_000_000] = [
            agent(a.at(t) + [0.4, 0], good, np.linspace(.3, .1, 6), .5, "REGULAR_VEHICLE", 1),
            agent(a.at(t) + [0.45, 0], bad, np.linspace(.3, .1, 6), .5, "REGULAR_VEHICLE", 2),
            agent(b.at(t) + [0.2, 0], np.stack([np.tile(b.at(t), (6, 1))] * 6), np.linspace(.3, .1, 6), .5,
                  "REGULAR_VEHICLE", 3),
        ]
    case("03_score_ties_within_frame", "equal detection scores: the later prediction goes first",
         {"log-a": w.gt_log()}, {"log-a": pred})

    # ties across frames and logs: tp / fp order decided by index
    rng = np.random.default_rng(3)
    w1, w2 = random_world(rng, 5, 4, cats=("REGULAR_VEHICLE",)), random_world(rng, 5, 4, cats=("REGULAR_VEHICLE",))
    p1 = predict(w1, rng, score_decimals=1, noise=0.6)
    p2 = predict(w2, rng, score_decimals=1, noise=0.6)
    case("04_score_ties_across_frames_and_logs", "scores rounded to 0.1: many ties across frames and logs",
         {"log-1": w1.gt_log(), "log-2": w2.gt_log()}, {"log-1": p1, "log-2": p2})

    # empty frames: a frame in the middle with no boxes (its predictions are ignored); futures break there
    rng = np.random.default_rng(4)
    w = random_world(rng, 8, 6, cats=("REGULAR_VEHICLE", "PEDESTRIAN"))
    w.empty = {3}
    p = predict(w, rng)
    p[START_NS + 3 * 500_000_000] = [agent(w.ego[3] + [5, 5], np.zeros((6, 6, 2)) + w.ego[3] + [5, 5],
                                           np.linspace(.3, .1, 6), 0.99, "REGULAR_VEHICLE", 77)]
    case("05_empty_frame_in_the_middle", "a frame without boxes: its FP is ignored, futures stop there",
         {"log-a": w.gt_log()}, {"log-a": p})

    # one-step futures: tracks that last two frames (never non-linear)
    w = World(6, ego_speed=1.0)
    for i in range(5):
        w.add("PEDESTRIAN", i, 2, (15 + 3 * i, 23), 1.0 * i, 1.4, turn=2.0)
    rng = np.random.default_rng(5)
    case("06_one_step_futures", "pedestrians seen in two frames only: one-step futures",
         {"log-a": w.gt_log()}, {"log-a": predict(w, rng, noise=0.2)})

    # turning agents only top-5 recovers: the good mode has rank 3
    w = World(8, ego_speed=2.0)
    for i in range(4):
        w.add("REGULAR_VEHICLE", 0, 8, (18 + 6 * i, 15 + 4 * i), 0.2 * i, 6.0, turn=0.6)
    rng = np.random.default_rng(6)
    p = predict(w, rng, good_rank=3, noise=0.1, fp_rate=0, p_detect=1.0)
    case("07_turning_top5_recovers", "turning cars whose right mode is ranked 4th: top-5", {"log-a": w.gt_log()},
         {"log-a": p})
    case("08_turning_top1_misses", "the same, top-1", {"log-a": w.gt_log()}, {"log-a": p}, top_k=1)

    # false positives of other profiles: static FPs must not hurt linear cells
    w = World(7, ego_speed=0.0)
    for i in range(3):
        w.add("REGULAR_VEHICLE", 0, 7, (20, 10 + 5 * i), 0.0, 6.0)
    rng = np.random.default_rng(8)
    p = predict(w, rng, noise=0.1, fp_rate=0, p_detect=1.0, good_rank=0)
    for t, ts in enumerate(sorted(p)):
        c = w.ego[t] + [-20, 10 + t]
        p[ts].append(agent(c, np.tile(c, (6, 6, 1)), np.linspace(.3, .1, 6), 0.95, "REGULAR_VEHICLE", 500 + t))
        c2 = w.ego[t] + [-20, -10 - t]
        lin = c2 + np.arange(1, 7)[:, None] * [3.0, 0.0]
        p[ts].append(agent(c2, np.stack([lin] * 6), np.linspace(.3, .1, 6), 0.97, "REGULAR_VEHICLE", 600 + t))
    case("09_fp_of_other_profiles", "high-score static and linear FPs among linear GT", {"log-a": w.gt_log()},
         {"log-a": p})

    # trailing FPs after full recall: 9 TP then 9 FP -> 0.995
    w = World(2, ego_speed=0.0)
    for i in range(9):
        w.add("BUS", 0, 2, (15 + 4 * i, 20), 0.0, 0.0)
    ts0 = START_NS
    agents = [agent(tr.at(0), np.tile(tr.at(0), (6, 6, 1)), np.linspace(.3, .1, 6), 0.9, "BUS", tr.tid)
              for tr in w.tracks]
    agents += [agent(w.ego[0] + [0, -20 - 2 * i], np.tile(w.ego[0] + [0, -20 - 2 * i], (6, 6, 1)),
                     np.linspace(.3, .1, 6), 0.1, "BUS", 100 + i) for i in range(9)]
    case("10_trailing_fps_after_full_recall", "9 TP then 9 FP: AP 0.995, not 1", {"log-a": w.gt_log()},
         {"log-a": {ts0: agents}})

    # range: GT and predictions beyond 50 m are dropped
    w = World(6, ego_speed=0.0)
    w.add("REGULAR_VEHICLE", 0, 6, (10 + 49.5, 20), 0.0, 0.0)
    w.add("REGULAR_VEHICLE", 0, 6, (10 + 50.5, 20), 0.0, 0.0)
    w.add("REGULAR_VEHICLE", 0, 6, (10 + 10, 20), 0.0, 0.0)
    rng = np.random.default_rng(10)
    p = predict(w, rng, noise=0.2, fp_rate=0)
    for ts in p:
        c = np.array([10 - 55.0, 20.0])
        p[ts].append(agent(c, np.tile(c, (6, 6, 1)), np.linspace(.3, .1, 6), 0.99, "REGULAR_VEHICLE", 900))
    case("11_range_filter", "boxes and predictions around the 50 m range", {"log-a": w.gt_log()}, {"log-a": p})

    # matched but forecast fails: the GT is taken, a second prediction cannot use it
    w = World(7, ego_speed=0.0)
    a = w.add("TRUCK", 0, 7, (20, 20), 0.0, 4.0)
    p = {}
    for t in range(7):
        f6 = a.pos[t + 1: t + 7]
        p[START_NS + t * 500_000_000] = [
            agent(a.at(t) + [0.3, 0], np.stack([f6 + [0, 8]] * 6), np.linspace(.3, .1, 6), 0.9, "TRUCK", 1),
            agent(a.at(t) + [0.6, 0], np.stack([f6] * 6), np.linspace(.3, .1, 6), 0.8, "TRUCK", 2)]
    case("12_gt_taken_by_failed_forecast", "the higher score takes the GT with a wrong forecast",
         {"log-a": w.gt_log()}, {"log-a": p})

    # exact threshold boundaries (strict <)
    w = World(3, ego_speed=0.0)
    a = w.add("REGULAR_VEHICLE", 0, 3, (20, 20), 0.0, 0.0)
    p = {START_NS + t * 500_000_000: [agent(a.at(t) + [0.5, 0], np.tile(a.at(t) + [2.0, 0], (6, 6, 1)),
                                            np.linspace(.3, .1, 6), 0.9, "REGULAR_VEHICLE", 1)] for t in range(3)}
    case("13_exact_threshold_boundaries", "offsets exactly 0.5 m and 2 m: strict comparisons",
         {"log-a": w.gt_log()}, {"log-a": p})

    # predictions at timestamps the GT does not have, and a log the GT does not have
    rng = np.random.default_rng(14)
    w = random_world(rng, 6, 5)
    p = predict(w, rng)
    p[START_NS + 250_000_000] = p[START_NS][:]
    case("14_predictions_off_the_gt_clock", "predictions at unknown timestamps and logs are ignored",
         {"log-a": w.gt_log()}, {"log-a": p, "log-unknown": {START_NS: p[START_NS][:]}})

    # five modes (prediction-profile scalar 5/6) and twelve-step predictions at N = 6
    rng = np.random.default_rng(15)
    w = random_world(rng, 8, 7, cats=("REGULAR_VEHICLE", "PEDESTRIAN", "BICYCLIST"))
    case("15_five_modes", "K = 5: av2's prediction profile uses FORECAST_SCALAR[5]", {"log-a": w.gt_log()},
         {"log-a": predict(w, rng, k=5)})
    rng = np.random.default_rng(16)
    w = random_world(rng, 7, 5, cats=("REGULAR_VEHICLE", "PEDESTRIAN"))
    case("16_twelve_step_predictions_at_n6", "T = 12 predictions scored at N = 6 (profile over all 12)",
         {"log-a": w.gt_log()}, {"log-a": predict(w, rng, steps=12)})

    # project class names, string track ids, a GT frame where a track is missing (future stops)
    rng = np.random.default_rng(17)
    w = random_world(rng, 8, 8, cats=("REGULAR_VEHICLE", "PEDESTRIAN", "TRUCK", "WHEELED_RIDER"), gaps=True)
    pr = predict(w, rng)
    for agents in pr.values():
        for a in agents:
            a["name"] = PROJECT.get(a["name"], a["name"])
    case("17_project_names_string_ids_gaps", "car / pedestrian / truck / e-scooter names, string ids, gaps",
         {"log-a": w.gt_log(name_map=PROJECT, str_ids=True)}, {"log-a": pr})

    # pedestrians: small class speed
    rng = np.random.default_rng(18)
    w = random_world(rng, 8, 7, cats=("PEDESTRIAN",), turn_share=0.6)
    case("18_pedestrians", "pedestrians walking, turning, standing", {"log-a": w.gt_log()},
         {"log-a": predict(w, rng, noise=0.15)})

    # no predictions at all, and predictions of a class absent from the GT
    rng = np.random.default_rng(19)
    w = random_world(rng, 5, 4, cats=("REGULAR_VEHICLE",))
    case("19_no_predictions", "GT but no predictions: AP 0, ADE/FDE 50", {"log-a": w.gt_log()}, {"log-a": {}})
    p = predict(w, rng)
    for agents in p.values():
        for a in agents:
            a["name"] = "BUS"
    case("20_only_wrong_class", "every prediction has a class the GT lacks", {"log-a": w.gt_log()}, {"log-a": p})

    # --- horizon 12 -------------------------------------------------------------------------------
    for i, (scaling, top_k) in enumerate((("horizon", 5), ("horizon", 1), ("time", 5), ("time", 1))):
        for seed in range(40 + 10 * i, 50 + 10 * i):  # the first world av2 does not crash on
            rng = np.random.default_rng(seed)
            w = random_world(rng, 11, 4, cats=("REGULAR_VEHICLE", "PEDESTRIAN", "BUS"), turn_share=0.5)
            n = len(written)
            case(f"{21 + i}_horizon12_{scaling}_top{top_k}", f"N = 12, {scaling} scaling, top-{top_k}",
                 {"log-a": w.gt_log()}, {"log-a": predict(w, rng, steps=12, noise=0.25, fp_rate=0.7)},
                 top_k=top_k, steps=12, scaling=scaling)
            if len(written) > n:
                break

    # --- random mixtures: several classes and logs ------------------------------------------------
    for i in range(10):
        for seed in range(100 + i, 1000 + i, 50):  # the first world av2 does not crash on
            rng = np.random.default_rng(seed)
            logs_gt, logs_pred = {}, {}
            for j in range(1 + i % 3):
                w = random_world(rng, int(rng.integers(4, 7)), int(rng.integers(3, 6)), turn_share=0.4,
                                 gaps=bool(i % 2))
                logs_gt[f"log-{i}-{j}"] = w.gt_log()
                logs_pred[f"log-{i}-{j}"] = predict(w, rng, noise=float(rng.uniform(0.1, 0.8)),
                                                     fp_rate=float(rng.uniform(0, 1.5)), confuse=0.1,
                                                     score_decimals=int(rng.integers(1, 4)))
            top_k = 5 if i % 4 else 1
            n = len(written)
            case(f"{25 + i}_random_mixture_{i}", f"random world {i}: {len(logs_gt)} logs, top-{top_k}", logs_gt,
                 logs_pred, top_k=top_k)
            if len(written) > n:
                break

    # non-linear motion of several classes: sharp turns, accelerating from a stop, braking
    w = World(9, ego_speed=2.0)
    for i, (cat, speed, turn, accel) in enumerate((("REGULAR_VEHICLE", 6.0, 0.8, 0.0), ("REGULAR_VEHICLE", 0.0, 0.0, 3.0),
                                                   ("TRUCK", 9.0, 0.0, -3.0), ("BICYCLIST", 5.0, -0.9, 0.0),
                                                   ("BUS", 4.0, 0.5, 1.0), ("PEDESTRIAN", 1.5, 1.2, 0.0))):
        w.add(cat, 0, 9, (14 + 5 * i, 10 + 3 * (i % 3)), 0.4 * i, speed, turn, accel)
    rng = np.random.default_rng(35)
    p = predict(w, rng, noise=0.3, fp_rate=0.5, p_detect=0.95)
    case("35_nonlinear_mix", "turning, accelerating and braking agents of five classes", {"log-a": w.gt_log()},
         {"log-a": p})

    total = sum(p.stat().st_size for p in written)
    print(f"wrote {len(written)} cases, {total / 1024:.0f} KiB, to {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
