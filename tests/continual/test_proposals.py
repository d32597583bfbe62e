"""Proposals: futures from the same track's later detections, moved by the recorded poses, gaps masked."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge_omen import geometry
from edge_omen.continual import proposals as props
from edge_omen.continual.proposals import FrameProposals, with_future_detections
from edge_omen.errors import BadInput

from continual_geometry import proposal

SECOND = 1_000_000_000


def _pose(x: float, yaw: float = 0.0) -> np.ndarray:
    return geometry.make_transform(geometry.rot_z(yaw), (x, 0.0, 0.0))


def _frame(k: int, t_s: float, pose: np.ndarray, *centres_by_track: tuple[int, tuple[float, float, float]]) -> FrameProposals:
    return FrameProposals(k, int(t_s * SECOND), pose,
                          tuple(proposal(np.zeros((13, 3)), track_id=t, center=c) for t, c in centres_by_track))


def test_future_detections_by_hand_with_a_gap_and_a_turn():
    # the ego drives 2 m per keyframe along map x, then turns left by 90 degrees at keyframe 3
    frames = [_frame(0, 0.0, _pose(0.0), (5, (10.0, 0.0, 0.8)), (6, (3.0, 3.0, 0.8))),
              _frame(1, 0.5, _pose(2.0), (5, (9.0, 0.0, 0.8))),  # map (11, 0)
              _frame(2, 1.0, _pose(4.0)),  # track 5 not detected: a gap
              _frame(3, 1.5, _pose(6.0, math.pi / 2), (5, (1.0, 0.0, 0.8)))]  # map (6, 1)
    out = with_future_detections(frames, steps=3)
    p = out[0].proposals[0]
    assert p.future_valid.tolist() == [True, False, True]
    np.testing.assert_allclose(p.future[[0, 2]], [[11.0, 0.0], [6.0, 1.0]], atol=1e-6)
    q = out[1].proposals[0]  # seen from keyframe 1 (map x = 2): keyframe 3's (6, 1) is at (4, 1)
    assert q.future_valid.tolist() == [False, True, False]  # keyframe 4 does not exist
    np.testing.assert_allclose(q.future[1], [4.0, 1.0], atol=1e-6)
    assert not out[0].proposals[1].future_valid.any()  # track 6 is never seen again
    assert not out[3].proposals[0].future_valid.any()  # the last keyframe has no future


def test_a_missing_keyframe_masks_its_step():
    frames = [_frame(0, 0.0, _pose(0.0), (1, (5.0, 0.0, 0.0))),
              _frame(1, 0.5, _pose(0.0), (1, (5.0, 1.0, 0.0))),
              _frame(3, 1.5, _pose(0.0), (1, (5.0, 3.0, 0.0)))]  # keyframe at 1.0 s was never recorded
    p = with_future_detections(frames, steps=3)[0].proposals[0]
    assert p.future_valid.tolist() == [True, False, True]
    np.testing.assert_allclose(p.future[2], [5.0, 3.0])


def test_propose_keeps_detections_above_theta_and_saves_them(confident_base, new_sequences, tmp_path):
    from edge_omen.model.checkpoint import load_checkpoint

    model = load_checkpoint(confident_base)[0]
    sp = props.propose(model, new_sequences[0], theta=0.3)
    scores = [p.score for f in sp.frames for p in f.proposals]
    assert sp.classes == ("car",) and sp.count > 0 and min(scores) > 0.3
    for f in sp.frames:
        assert [p.score for p in f.proposals] == sorted((p.score for p in f.proposals), reverse=True)
        assert all(p.keypoints.shape == (model.cfg.num_points, 3) for p in f.proposals)
    path = tmp_path / "p.npz"
    props.save(sp, path, model.cfg.num_points, model.cfg.future_steps)
    back = props.load(path)
    assert back.sequence_id == sp.sequence_id and back.count == sp.count and back.theta == {c: 0.3 for c in model.classes}
    a, b = sp.frames[2].proposals[0], back.frames[2].proposals[0]
    assert (a.track_id, a.label, a.center) == (b.track_id, b.label, b.center)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.future_valid, b.future_valid)
    high = props.propose(model, new_sequences[0], theta=0.99)
    assert high.count == 0
    with pytest.raises(BadInput, match="theta"):
        props.propose(model, new_sequences[0], theta=1.0)


def test_a_corrupt_proposals_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(BadInput, match="not a readable proposals file"):
        props.load(bad)
