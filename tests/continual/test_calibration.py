"""θ per old class from the old model on labelled sequences (continual/calibration.py), and a step with it."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest

from edge_omen.continual import proposals as props
from edge_omen.continual.calibration import ScoreCurve, best_threshold, calibrate, score_curves
from edge_omen.continual.masks import masks_directory
from edge_omen.continual.quality import greedy_match
from edge_omen.continual.step import StepSpec, pseudo_label_sets
from edge_omen.errors import BadInput, UsageError
from edge_omen.model.checkpoint import load_checkpoint
from edge_omen.sequence.reader import SequenceReader
from edge_omen.train.data import DEFAULT_MIN_VISIBILITY, ExtraLabels


def test_the_cut_with_the_largest_f1_sets_theta_between_two_scores():
    curve = ScoreCurve([0.9, 0.2, 0.6, 0.8, 0.7, 0.1], [True, False, True, True, False, False], objects=4)
    t = best_threshold("car", curve, fallback=0.3, floor=0.05)
    # kept k best: F1 = .40 .67 .57 .75 .67 .60 -> the four best (0.9, 0.8, 0.7, 0.6), θ between 0.6 and 0.2
    assert t.theta == pytest.approx(0.4)
    assert (t.detections, t.precision, t.recall, t.f1, t.calibrated) == (4, 0.75, 0.75, 0.75, True)
    assert sum(s > t.theta for s in curve.scores) == t.detections


def test_tied_scores_are_never_split_and_the_last_cut_goes_to_the_floor():
    t = best_threshold("car", ScoreCurve([0.5, 0.5], [True, False], objects=1), fallback=0.3, floor=0.05)
    assert t.detections == 2 and t.theta == pytest.approx(0.275)  # halfway to the floor: a tie is never split
    t = best_threshold("car", ScoreCurve([0.07], [True], objects=1), fallback=0.3, floor=0.05)
    assert t.theta == pytest.approx(0.06) and t.recall == 1.0


def test_nothing_to_learn_from_keeps_the_fixed_theta():
    for curve in (ScoreCurve([0.9, 0.4], [False, False], objects=3), ScoreCurve([0.9], [False], objects=0),
                  ScoreCurve([], [], objects=0)):
        t = best_threshold("bus", curve, fallback=0.3, floor=0.05)
        assert (t.theta, t.calibrated, t.precision) == (0.3, False, None)


def test_greedy_match_returns_the_object_each_detection_took():
    found = [("car", 0.0, 0.0, 0.5), ("car", 0.5, 0.0, 0.9), ("bus", 10.0, 0.0, 0.8), ("car", 30.0, 0.0, 0.7)]
    truth = [("car", 0.4, 0.0), ("car", 0.0, 1.5), ("bus", 11.0, 0.0)]
    # the 0.9 car takes the nearest object (0), the 0.5 car the next one within 2 m (1); nothing near 30 m
    assert greedy_match(found, truth, 2.0) == [1, 0, 2, -1]


def test_curves_count_every_labelled_object_in_range_and_skip_weight_zero_ones(world, confident_base):
    model = load_checkpoint(confident_base)[0]
    seqs = world["base"]
    curves = score_curves(model, seqs, None, ["car"])
    expected = 0
    for p in seqs:
        for kf in SequenceReader(p).keyframes(with_images=False):
            expected += sum(b.label == "car" and b.visibility >= DEFAULT_MIN_VISIBILITY
                            and math.hypot(b.center[0], b.center[1]) <= model.cfg.max_range_m for b in kf.boxes or ())
    c = curves["car"]
    assert expected > 0 and c.objects == expected and sum(c.hits) <= c.objects and len(c.scores) > sum(c.hits)
    assert min(c.scores) > model.cfg.track_threshold

    # every car made weight 0 (e.g. unconfirmed pseudo-labels): no objects, and no detection on them counts
    def zero(path, meta):
        kfs = SequenceReader(path).keyframes(with_images=False)
        return ExtraLabels({kf.timestamp_ns: [replace(b, weight=0.0) for b in kf.boxes or () if b.label == "car"]
                            for kf in kfs}, replace_classes=("car",))

    hidden = score_curves(model, seqs, zero, ["car"])["car"]
    assert hidden.objects == 0 and not any(hidden.hits) and len(hidden.scores) == len(c.scores) - sum(c.hits)
    t = calibrate(model, seqs, zero, ["car"], fallback=0.3)["car"]
    assert (t.theta, t.calibrated) == (0.3, False)


def test_a_step_proposes_with_the_calibrated_thresholds_and_keeps_them_on_resume(world, confident_base, mask_dir,
                                                                                tmp_path):
    spec = StepSpec(model=confident_base, new=world["new"], new_classes=("pedestrian",), replay=world["base"],
                    replay_labels=None, workdir=tmp_path / "w", masks=masks_directory(mask_dir), calibrate_theta=True)
    label_sets, _ = pseudo_label_sets(spec)
    state = json.loads((tmp_path / "w" / "step.json").read_text())
    expected = calibrate(load_checkpoint(confident_base)[0], world["base"], None, ["car"], 0.3)["car"]
    assert state["theta"] == {"car": expected.theta} and state["calibration"]["car"] == expected.to_json()
    assert expected.calibrated and state["fingerprint"]["calibrate_theta"] is True
    assert all(ls.producer["theta"] == {"car": expected.theta} for ls in label_sets)
    for f in (tmp_path / "w" / "proposals").glob("*.npz"):
        sp = props.load(f)
        assert sp.theta == {"car": expected.theta}
        assert all(p.score > expected.theta for fr in sp.frames for p in fr.proposals)
    again, _ = pseudo_label_sets(spec)  # resumed: the phases are done, nothing is calibrated again
    assert [ls.keyframes.keys() for ls in again] == [ls.keyframes.keys() for ls in label_sets]


def test_calibration_is_refused_where_there_are_no_pseudo_labels(world, confident_base, tmp_path):
    spec = StepSpec(model=confident_base, new=world["new"], new_classes=("pedestrian",), replay=world["base"],
                    replay_labels=None, workdir=tmp_path / "w", method="forgetting", calibrate_theta=True)
    with pytest.raises(UsageError, match="no threshold to calibrate"):
        pseudo_label_sets(spec)
    with pytest.raises(BadInput, match="theta of class car"):
        props.class_thresholds({"bus": 0.2}, ("car",))
