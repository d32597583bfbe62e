"""Filter quality against simulated ground truth, on a hand-made label set."""

from __future__ import annotations

from dataclasses import replace

from edge_omen.continual.quality import filter_quality
from edge_omen.sequence.reader import SequenceReader
from edge_omen.store.labels import Label, LabelSet


def test_true_and_false_proposals_are_told_apart_by_the_ground_truth(new_sequences):
    seq = new_sequences[0]
    kfs = list(SequenceReader(seq).keyframes(with_images=False))
    car = next(b for b in kfs[0].gt_boxes if b.label == "car")  # not annotated (a pedestrian step), still known
    frames = {}
    kept_tp = Label(replace(car, track_id=1, weight=1.0), score=0.9)
    duplicate = Label(replace(car, track_id=2, center=(car.center[0] + 0.5, *car.center[1:]), weight=1.0), score=0.6)
    phantom = Label(replace(car, track_id=3, center=(car.center[0] + 30.0, car.center[1] + 30.0, 1.0), weight=0.0),
                    score=0.8)
    frames[kfs[0].timestamp_ns] = (kept_tp, duplicate, phantom)
    later = next(b for b in kfs[1].gt_boxes if b.track_id == car.track_id)
    frames[kfs[1].timestamp_ns] = (Label(replace(later, track_id=1, weight=0.0), score=0.9),)  # same track: not tested
    ls = LabelSet(SequenceReader(seq).meta.sequence_id, "pseudo", ("car",), {}, frames)
    q = filter_quality({seq: ls})
    a, t = q["classes"]["car"]["all"], q["classes"]["car"]["tested"]
    assert (a["tp"], a["fp"], a["tp_kept"], a["fp_zeroed"]) == (2, 2, 1, 1)
    assert (a["tp_kept_share"], a["fp_zeroed_share"]) == (0.5, 0.5)
    assert (t["tp"], t["fp"], t["tp_kept"], t["fp_zeroed"]) == (1, 2, 1, 1)  # keyframe 1's label skipped the test
    assert t["precision_before"] == round(1 / 3, 4) and t["precision_after"] == 0.5
    assert q["all"] == q["classes"]["car"]
    cars = sum(b.label == "car" for kf in kfs for b in kf.gt_boxes)
    assert a["ground_truth"] == cars and a["recall"] == round(2 / cars, 4)  # the phantom takes no car
    near = filter_quality({seq: ls}, range_m=0.01)["classes"]["car"]["all"]  # nothing is that close to the ego
    assert near["ground_truth"] == 0 and near["recall"] is None
