"""The evaluation core: GT and predictions from sequences (ego frame -> map), and the report."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge_omen import geometry
from edge_omen.errors import BadInput
from edge_omen.metrics.evaluate import (SequenceFrames, evaluate_sequences, gt_layout, prediction_layout,
                                        read_sequence)
from edge_omen.prediction import Prediction
from edge_omen.sequence.records import Box3D
from edge_omen.sequence.sample import write_sample_sequence

N = 12


def _turning_world(n_frames=20):
    """An ego that drives a circle (so its frame rotates) past a car driving straight along map x and a
    pedestrian standing still; boxes given in each keyframe's ego frame."""
    ts, poses, boxes, map_xy = [], [], [], {}
    for i in range(n_frames):
        t = 0.5 * i
        yaw = 0.15 * t
        ego = geometry.make_transform(geometry.rot_z(yaw), (5.0 * np.sin(0.15 * t) / 0.15, 5.0 * (1 - np.cos(0.15 * t)) / 0.15, 0.0))
        inv = geometry.invert(ego)
        car = np.array([-10.0 + 8.0 * t, 6.0, 0.8])
        ped = np.array([15.0, -4.0, 0.9])
        map_xy[(1, i)], map_xy[(2, i)] = car[:2], ped[:2]
        vel = inv[:2, :2] @ np.array([8.0, 0.0])
        kb = (Box3D(1, "car", tuple(geometry.transform(inv, car)), (4.5, 1.9, 1.6), -yaw, tuple(vel)),
              Box3D(2, "pedestrian", tuple(geometry.transform(inv, ped)), (0.6, 0.6, 1.8), 0.0, (0.0, 0.0)))
        ts.append(1_000 + i * 500_000_000)
        poses.append(ego)
        boxes.append(kb)
    return SequenceFrames("turning", ts, poses, boxes, ("car", "pedestrian")), map_xy


def _perfect_predictions(seq: SequenceFrames, noise=0.0, rng=None, k=6):
    """Predictions built from the GT itself: the true future, expressed in each keyframe's ego frame,
    extrapolated with the box velocity past the end of the sequence."""
    out = {}
    for i, (t, pose, boxes) in enumerate(zip(seq.timestamps_ns, seq.ego_poses, seq.boxes)):
        inv = geometry.invert(pose)
        preds = []
        for b in boxes:
            fut = []
            for j in range(1, N + 1):
                if i + j < len(seq.boxes):
                    other = next(o for o in seq.boxes[i + j] if o.track_id == b.track_id)
                    p_map = geometry.transform(seq.ego_poses[i + j], np.array(other.center))
                    fut.append(geometry.transform(inv, p_map)[:2])
                else:
                    fut.append(fut[-1] + 0.5 * np.array(b.velocity) if fut else
                               np.array(b.center[:2]) + 0.5 * np.array(b.velocity))
            fut = np.array(fut)
            if noise:
                fut = fut + rng.normal(0, noise, fut.shape)
            modes = np.stack([fut] + [fut + 10.0 * (m + 1) for m in range(k - 1)])
            preds.append(Prediction(b.track_id, b.label, 0.9, b.center, b.size, b.yaw, b.velocity, modes,
                                    np.linspace(0.5, 0.1, k)))
        out.setdefault(seq.sequence_id, {})[t] = preds
    return out


def test_gt_is_in_the_map_frame_with_per_box_and_frame_ego():
    seq, map_xy = _turning_world()
    gt = gt_layout([seq])["turning"]
    assert len(gt) == 20
    for i, fr in enumerate(gt):
        for tid, xyz in zip(fr["track_id"], fr["translation_m"]):
            np.testing.assert_allclose(xyz[:2], map_xy[(tid, i)], atol=1e-9)
        np.testing.assert_allclose(fr["ego_frame_translation_m"], seq.ego_poses[i][:3, 3])
        assert fr["name"] == ["REGULAR_VEHICLE", "PEDESTRIAN"]
    # the car's velocity, rotated back into the map, is (8, 0)
    np.testing.assert_allclose(gt[7]["velocity_m_per_s"][0], [8.0, 0.0, 0.0], atol=1e-9)


def test_perfect_predictions_score_one_everywhere():
    seq, _ = _turning_world()
    report = evaluate_sequences([seq], _perfect_predictions(seq), classes=["car", "pedestrian"])
    s = report.summary()
    assert s["car"]["AP_f_linear"] == pytest.approx(1.0)
    assert math.isnan(s["car"]["AP_f_static"])  # no static car
    assert s["pedestrian"]["AP_f_static"] == pytest.approx(1.0)
    assert s["All"]["mAP_f"] == pytest.approx(1.0)
    assert s["car"]["EPA"] == pytest.approx(1.0) and s["pedestrian"]["EPA"] == pytest.approx(1.0)
    assert s["All"]["AP"] == pytest.approx(1.0)
    assert s["All"]["AMOTA"] == pytest.approx(1.0)
    assert report.epa.per_class["REGULAR_VEHICLE"].gt_valid == 20 - N  # a last step 12 frames later
    assert report.notes == []
    with_bus = evaluate_sequences([seq], _perfect_predictions(seq), classes=["car", "bus"])
    assert math.isnan(with_bus.summary()["bus"]["mAP_f"]) and with_bus.summary()["All"]["mAP_f"] == pytest.approx(1.0)
    assert with_bus.notes == ["No ground truth of bus in 20 frames: its scores are undefined (–), not zero; "
                              "check --classes and that the data is labelled for them."]


def test_modes_in_the_wrong_frame_fail_forecasting_but_not_detection():
    seq, _ = _turning_world()
    preds = _perfect_predictions(seq)
    for t, ps in preds["turning"].items():  # forget the ego rotation: modes mirrored across ego x
        preds["turning"][t] = [Prediction(p.track_id, p.label, p.score, p.center, p.size, p.yaw, p.velocity,
                                          p.modes * np.array([1.0, -1.0]), p.mode_scores) for p in ps]
    s = evaluate_sequences([seq], preds, classes=["car"]).summary()
    assert s["car"]["AP"] == pytest.approx(1.0)
    assert s["car"]["mAP_f"] < 0.5


def test_sample_sequence_from_disk(tmp_path):
    path = write_sample_sequence(tmp_path / "s.mcap", keyframes=16)
    seq = read_sequence(path)
    assert seq.sequence_id == "s" and len(seq.timestamps_ns) == 16
    gt = gt_layout([seq])["s"]
    # car 1: ego x = 12 + 6 t - 2 t, the ego at 2 t: map x = 12 + 6 t
    for i, fr in enumerate(gt):
        j = fr["track_id"].index(1)
        assert fr["translation_m"][j][0] == pytest.approx(12 + 6 * 0.5 * i)
    rng = np.random.default_rng(0)
    rep = evaluate_sequences([seq], _perfect_predictions(seq, noise=0.3, rng=rng))
    d = rep.to_dict()
    assert set(d["summary"]) == {"car", "pedestrian", "All"}
    assert 0.3 < d["summary"]["All"]["mAP_f"] <= 1.0
    assert "| car |" in rep.markdown()


def test_prediction_errors_name_the_record():
    seq, _ = _turning_world()
    preds = _perfect_predictions(seq)
    t = seq.timestamps_ns[3]
    p = preds["turning"][t][0]
    preds["turning"][t][0] = Prediction(p.track_id, p.label, p.score, p.center, p.size, p.yaw, p.velocity,
                                        p.modes[:, :6], p.mode_scores)
    with pytest.raises(BadInput, match=f"prediction 0 of sequence 'turning' at timestamp_ns {t}"):
        prediction_layout([seq], preds, N)
    preds["turning"][t][0] = Prediction(p.track_id, "spaceship", p.score, p.center, p.size, p.yaw, p.velocity,
                                        p.modes, p.mode_scores)
    with pytest.raises(BadInput, match=r"unknown class 'spaceship'"):
        evaluate_sequences([seq], preds)
    with pytest.raises(BadInput, match="no such keyframe"):
        prediction_layout([seq], {"turning": {12345: []}}, N)
