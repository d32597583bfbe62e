"""Hand-computed EPA, nuScenes-style detection AP and AMOTA."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge_omen.metrics.ap import nuscenes_ap
from edge_omen.metrics.detection import detection_ap
from edge_omen.metrics.epa import EpaSettings, epa
from edge_omen.metrics.layout import load_ground_truth, load_predictions
from edge_omen.metrics.tracking import amota

from metrics_build import agent, gt_frame, ts


def _load(gt_obj, pred_obj):
    gt = load_ground_truth(gt_obj)
    return gt, load_predictions(pred_obj, gt)


# ---------------------------------------------------------------------------------------------- EPA

def _epa_world(n_future=12):
    """Three cars standing still, each present for n_future more frames."""
    frames = [gt_frame(i, [(1, "car", (10, 0)), (2, "car", (20, 0)), (3, "car", (30, 0))]) for i in range(n_future + 1)]
    return {"log": frames}


def test_epa_hits_misses_and_false_positives():
    hit = agent((10.5, 0))  # matched, every mode ends at its GT: hit
    far_end = agent((20.3, 0), modes=np.tile([20.0, 3.0], (6, 12, 1)))  # matched, ends 3 m away: no hit
    also_ok = agent((29.0, 0.5), modes=np.concatenate([np.tile([25.0, 0.0], (5, 12, 1)),
                                                       np.tile([31.0, 1.0], (1, 12, 1))]))  # best mode 1.41 m
    fp = agent((50.0 - 10, 10))  # nothing within 2 m
    gt, preds = _load(_epa_world(), {"log": {str(ts(0)): [hit, far_end, also_ok, fp]}})
    r = epa(gt, preds, EpaSettings(score_threshold=0.0), classes=["car"])
    c = r.per_class["REGULAR_VEHICLE"]
    # frame 0: 3 GT with a last step, 2 hits, 1 unmatched; frames 1..12: GT without predictions
    assert (c.hits, c.matched, c.unmatched_predictions) == (2, 3, 1)
    assert c.gt_valid == 3  # only frame 0 has GT whose track exists 12 frames later
    assert c.epa == pytest.approx((2 - 0.5 * 1) / 3)


def test_epa_is_negative_when_false_positives_dominate_and_clamps_on_request():
    fps = [agent((10 + 5 * i, 30)) for i in range(3)]
    gt, preds = _load(_epa_world(), {"log": {str(ts(0)): fps}})
    r = epa(gt, preds, EpaSettings(score_threshold=0.0))
    assert r.per_class["REGULAR_VEHICLE"].epa == pytest.approx((0 - 0.5 * 3) / 3)  # -0.5
    assert epa(gt, preds, EpaSettings(score_threshold=0.0, clamp=True)).per_class["REGULAR_VEHICLE"].epa == 0.0


def test_epa_score_threshold_drops_low_scores_and_hungarian_beats_greedy():
    # two GT 1.5 m apart; the greedy choice for the first prediction would strand the second
    frames = [gt_frame(i, [(1, "car", (0, 0)), (2, "car", (1.5, 0))]) for i in range(13)]
    a = agent((0.8, 0), modes=np.tile([0.0, 0.0], (6, 12, 1)))
    b = agent((-1.0, 0), modes=np.tile([0.0, 0.0], (6, 12, 1)))
    low = agent((1.5, 0), score=0.1)
    gt, preds = _load({"log": frames}, {"log": {str(ts(0)): [a, b, low]}})
    c = epa(gt, preds, EpaSettings(score_threshold=0.3)).per_class["REGULAR_VEHICLE"]
    # Hungarian: b -> GT 1 (1.0 m), a -> GT 2 (0.7 m); a's modes end 1.5 m from GT 2: a hit; b's at GT 1: hit
    assert (c.matched, c.hits, c.unmatched_predictions) == (2, 2, 0)
    assert c.epa == pytest.approx(1.0)


def test_epa_per_class_pooled_and_mean():
    frames = [gt_frame(i, [(1, "car", (10, 0)), (2, "pedestrian", (5, 5))]) for i in range(13)]
    gt, preds = _load({"log": frames}, {"log": {str(ts(0)): [agent((10, 0)), agent((5, 5), "pedestrian"),
                                                             agent((30, 30), "pedestrian")]}})
    r = epa(gt, preds, EpaSettings(score_threshold=0.0))
    assert r.per_class["REGULAR_VEHICLE"].epa == 1.0
    assert r.per_class["PEDESTRIAN"].epa == 0.5
    assert r.pooled.epa == pytest.approx((2 - 0.5) / 2)
    assert r.mean == pytest.approx(0.75)


def test_epa_without_gt_last_step_is_nan():
    gt, preds = _load(_epa_world(n_future=3), {"log": {str(ts(0)): [agent((10, 0))]}})
    assert math.isnan(epa(gt, preds, EpaSettings(score_threshold=0.0)).per_class["REGULAR_VEHICLE"].epa)


# ---------------------------------------------------------------------------------------------- detection AP

def test_nuscenes_ap_formula_by_hand():
    # 2 TP of 4 GT: precision 1 up to recall 0.5, 0 after. Points 0.11..0.50 (40 of 90) give 0.9 each.
    assert nuscenes_ap(np.array([True, True]), np.array([False, False]), 4) == pytest.approx(40 * 0.9 / 90 / 0.9)
    # a trailing FP lowers the point at recall 0.5 to precision 2/3 (no envelope)
    tp = np.array([True, True, False])
    assert nuscenes_ap(tp, ~tp, 4) == pytest.approx((39 * 0.9 + (2 / 3 - 0.1)) / 90 / 0.9)
    assert nuscenes_ap(np.array([False]), np.array([True]), 3) == 0.0
    assert math.isnan(nuscenes_ap(np.array([True]), np.array([False]), 0))


def test_detection_ap_matches_per_threshold_and_ignores_unlearned_classes():
    frames = [gt_frame(0, [(1, "car", (0, 0)), (2, "car", (10, 0)), (3, "car", (20, 0)), (4, "car", (30, 0)),
                           (5, "truck", (5, 5))])]
    preds = [agent((0.1, 0), score=0.9), agent((10.7, 0), score=0.8), agent((25, 0), score=0.7),
             agent((20.3, 0), score=0.6), agent((5, 5), "truck", score=0.99)]
    gt, pr = _load({"log": frames}, {"log": {str(ts(0)): preds}})
    r = detection_ap(gt, pr, classes=["car"])
    assert list(r.per_class) == ["REGULAR_VEHICLE"]
    ap = r.ap["REGULAR_VEHICLE"]
    # 0.5 m: T F F T; 1, 2, 4 m: T T F T (the 4 m run: 25 is 5 m from 20 and 30)
    assert ap[0.5] == pytest.approx(nuscenes_ap(np.array([1, 0, 0, 1], bool), np.array([0, 1, 1, 0], bool), 4))
    for t in (1.0, 2.0, 4.0):
        assert ap[t] == pytest.approx(nuscenes_ap(np.array([1, 1, 0, 1], bool), np.array([0, 0, 1, 0], bool), 4))
    assert r.mAP == pytest.approx(np.mean(list(ap.values())))
    # a learned class without GT is nan and left out of the mean (the devkit would count it 0)
    r2 = detection_ap(gt, pr, classes=["car", "bus"])
    assert math.isnan(r2.per_class["BUS"]) and r2.mAP == pytest.approx(r.mAP)


# ---------------------------------------------------------------------------------------------- AMOTA

def _track(n, xs, tid="car", skip=()):
    return [(i, x) for i, x in zip(range(n), xs) if i not in skip]


def _amota(gt_boxes, pred_boxes, n_frames):
    """gt_boxes / pred_boxes: {track_id: [(frame, x) ...]} (y = 0); pred scores 0.9 unless (frame, x, s)."""
    frames = []
    for i in range(n_frames):
        frames.append(gt_frame(i, [(t, "car", (x, 0.0)) for t, b in gt_boxes.items() for f, x in b if f == i]))
    pred = {}
    for t, boxes in pred_boxes.items():
        for b in boxes:
            f, x = b[0], b[1]
            s = b[2] if len(b) > 2 else 0.9
            pred.setdefault(str(ts(f)), []).append(agent((x, 0.0), score=s, track_id=t))
    gt, pr = _load({"log": frames}, {"log": pred})
    return amota(gt, pr).per_class["REGULAR_VEHICLE"]


def test_amota_perfect_tracking_is_one():
    r = _amota({1: _track(4, [0, 3, 6, 9])}, {7: _track(4, [0, 3, 6, 9])}, 4)
    assert r.amota == 1.0 and r.id_switches == 0


def test_amota_identity_switch():
    # hypothesis 7 for frames 0-1, hypothesis 8 for frames 2-3: one switch; matches 3 of 4 GT boxes, so
    # recall 0.75 reaches 29 of the 40 thresholds, each with MOTAR = 1 - (0 + 1 + 0 - 0.25 * 4) / 3 = 1
    r = _amota({1: _track(4, [0, 3, 6, 9])}, {7: [(0, 0), (1, 3)], 8: [(2, 6), (3, 9)]}, 4)
    assert r.id_switches == 1
    assert r.amota == pytest.approx(29 / 40)


def test_amota_track_scores_are_averaged_over_the_track():
    # a false track scored 1.0 in one frame and 0.0 in three averages 0.25, below the true track's 0.9
    fp = [(0, 40, 1.0), (1, 40, 0.0), (2, 40, 0.0), (3, 40, 0.0)]
    assert _amota({1: _track(4, [0, 3, 6, 9])}, {7: _track(4, [0, 3, 6, 9]), 8: fp}, 4).amota == 1.0
    fp_high = [(f, 40, 0.95) for f in range(4)]  # above it: present at every threshold, MOTAR 1 - 4/4 = 0
    assert _amota({1: _track(4, [0, 3, 6, 9])}, {7: _track(4, [0, 3, 6, 9]), 8: fp_high}, 4).amota == 0.0


def test_amota_gap_inside_a_track_is_interpolated():
    # GT missing in frame 2 is filled at the midpoint; so is a prediction missing in frame 1
    r = _amota({1: _track(4, [0, 3, 6, 9], skip=(2,))}, {7: _track(4, [0, 3, 6, 9], skip=(1,))}, 4)
    assert r.num_gt == 4 and r.amota == 1.0


def test_amota_two_frame_gap_uses_the_devkits_swapped_weights():
    # GT at x = 0 (frame 0) and 9 (frame 3): the devkit fills frame 1 with 6 and frame 2 with 3
    gt = {1: [(0, 0), (3, 9)]}
    true_line = _amota(gt, {7: _track(4, [0, 3, 6, 9])}, 4)
    swapped = _amota(gt, {7: _track(4, [0, 6, 3, 9])}, 4)
    assert swapped.amota == 1.0
    # on the true line, frames 1-2 are 3 m off: 2 matches, 2 misses, 2 FPs -> recall 0.5 reaches 18
    # thresholds, each with MOTAR = 1 - (2 + 0 + 2 - 0.5 * 4) / 2 = 0
    assert true_line.amota == 0.0
