"""The temporal instance bank: propagation with velocity and ego motion, stable track ids, resets."""

import math

import pytest
import torch

from edge_omen import geometry
from edge_omen.model.box import COS_YAW, SIN_YAW, VX, VY, X, Y, propagate_boxes
from edge_omen.model.instance_bank import InstanceBank


def _box(x, y, yaw, vx, vy):
    b = torch.zeros(11)
    b[X], b[Y], b[SIN_YAW], b[COS_YAW], b[VX], b[VY] = x, y, math.sin(yaw), math.cos(yaw), vx, vy
    return b


def _pose(x, y, yaw):
    return torch.tensor(geometry.make_transform(geometry.rot_z(yaw), (x, y, 0.0)))


def test_propagation_moves_with_velocity_then_ego_motion():
    box = _box(10.0, 0.0, 0.0, 4.0, 0.0)[None, None]  # 4 m/s along ego x
    prev_pose, cur_pose = _pose(0, 0, 0), _pose(1.0, 0.0, math.pi / 2)  # ego moved 1 m and turned left 90 deg
    prev_to_cur = torch.linalg.inv(cur_pose) @ prev_pose
    out = propagate_boxes(box, torch.tensor([0.5]), prev_to_cur[None])
    # the object is at (12, 0) in the old frame = (12, 0) in the map; seen from (1, 0) facing +y: (0, -11)
    assert out[0, 0, X].item() == pytest.approx(0.0, abs=1e-5)
    assert out[0, 0, Y].item() == pytest.approx(-11.0, abs=1e-5)
    # heading and velocity rotate by -90 degrees too
    assert math.atan2(out[0, 0, SIN_YAW], out[0, 0, COS_YAW]) == pytest.approx(-math.pi / 2, abs=1e-5)
    assert out[0, 0, VX].item() == pytest.approx(0.0, abs=1e-5) and out[0, 0, VY].item() == pytest.approx(-4.0, abs=1e-5)


def _step(bank, state, t, pose, boxes, scores):
    """One frame through the bank as the model drives it: get -> update -> cache.

    boxes (N, 11) are this frame's fresh detections; scores (N,) or a function of the slots' boxes after
    the update (carried slots first), standing in for the detector's scores."""
    feature, anchor, carried, dt = bank.get(1, state, torch.tensor([t], dtype=torch.float64), pose[None])
    fresh_scores = scores if torch.is_tensor(scores) else torch.full((len(boxes),), 0.5)
    feature, anchor = bank.update(feature, boxes[None], torch.logit(fresh_scores)[None, :, None], carried)
    slot_scores = scores if torch.is_tensor(scores) else scores(anchor[0])
    history = bank.history(state, carried, 1)
    return bank.cache(feature, anchor, slot_scores[None], state, carried, history,
                      torch.tensor([t], dtype=torch.float64), pose[None]), anchor, carried


def test_a_moving_box_keeps_its_track_id_over_frames(tiny_cfg):
    bank = InstanceBank(tiny_cfg, torch.zeros(tiny_cfg.num_anchors, 11))
    n = tiny_cfg.num_anchors
    v = 5.0  # m/s along map x; the ego drives 2 m/s along map x
    state, ids = None, []
    for i in range(6):
        t = 0.5 * i
        pose = _pose(2.0 * t, 0.0, 0.0)
        obj = _box(10.0 + (v - 2.0) * t, 3.0, 0.0, v, 0.0)  # in the current ego frame
        boxes = torch.stack([_box(-30 + 4 * k, -20, 0, 0, 0) for k in range(n)])
        boxes[3] = obj

        def detector(slots):  # the slot nearest the object scores high (first one wins: the carried copy)
            d = (slots[:, X:Y + 1] - obj[X:Y + 1]).norm(dim=1)
            s = torch.full((n,), 0.02)
            s[int(torch.argmin(d))] = 0.9
            return s

        (state, track_id), anchor, carried = _step(bank, state, t, pose, boxes, detector)
        if carried is not None:
            # the carried copy (slot 0 after the update) was predicted where the object now is
            assert carried.anchor[0, 0, X].item() == pytest.approx(obj[X].item(), abs=1e-4)
            assert carried.anchor[0, 0, Y].item() == pytest.approx(3.0, abs=1e-4)
        best = int(torch.argmax(detector(anchor[0])))
        ids.append(int(track_id[0, best]))
        assert state.track_id[0, 0] == ids[-1]  # the best slot is carried first
    assert len(set(ids)) == 1 and ids[0] >= 1


def test_new_slots_get_new_ids_and_low_scores_none(tiny_cfg):
    bank = InstanceBank(tiny_cfg, torch.zeros(tiny_cfg.num_anchors, 11))
    n = tiny_cfg.num_anchors
    scores = torch.full((n,), 0.01)
    scores[[2, 5]] = torch.tensor([0.5, 0.7])
    (state, ids), _, _ = _step(bank, None, 0.0, _pose(0, 0, 0), torch.zeros(n, 11), scores)
    assert sorted(ids[0, [2, 5]].tolist()) == [1, 2]
    assert (ids[0, [i for i in range(n) if i not in (2, 5)]] == -1).all()
    assert state.next_track_id.item() == 3


def test_gap_over_two_seconds_resets(tiny_cfg):
    bank = InstanceBank(tiny_cfg, torch.zeros(tiny_cfg.num_anchors, 11))
    n = tiny_cfg.num_anchors
    scores = torch.full((n,), 0.9)
    (state, _), _, _ = _step(bank, None, 0.0, _pose(0, 0, 0), torch.zeros(n, 11), scores)
    _, _, carried, _ = bank.get(1, state, torch.tensor([0.5], dtype=torch.float64), _pose(0, 0, 0)[None])
    assert carried.valid.all()
    _, _, carried, _ = bank.get(1, state, torch.tensor([2.6], dtype=torch.float64), _pose(0, 0, 0)[None])
    assert not carried.valid.any()
    (state2, ids), _, _ = _step(bank, state, 2.6, _pose(0, 0, 0), torch.zeros(n, 11), scores)
    assert ids.min() > state.track_id.max()  # after the reset every slot is a new track


def test_carried_scores_decay(tiny_cfg):
    bank = InstanceBank(tiny_cfg, torch.zeros(tiny_cfg.num_anchors, 11))
    n = tiny_cfg.num_anchors
    s1 = torch.full((n,), 0.1)
    s1[0] = 0.9
    (state, _), _, _ = _step(bank, None, 0.0, _pose(0, 0, 0), torch.zeros(n, 11), s1)
    assert state.confidence[0, 0].item() == pytest.approx(0.9)
    (state, _), _, _ = _step(bank, state, 0.5, _pose(0, 0, 0), torch.zeros(n, 11), torch.full((n,), 0.1))
    assert state.confidence.max().item() == pytest.approx(0.6 * 0.9)


def test_tracker_ids_are_unique_per_frame_and_carried(tiny_model, tiny_cfg, make_frame):
    model = tiny_model.eval()
    with torch.no_grad():
        for layer in model.layers:  # make every slot confident enough to be tracked
            layer.refine.cls[-1].bias.fill_(3.0)
        state, prev = None, None
        for i in range(3):
            out, new_state = model(make_frame(tiny_cfg, batch=1, t=0.5 * i, seed=i), state)
            ids = out.track_id[0]
            assert (ids >= 1).all() and len(set(ids.tolist())) == len(ids)
            if prev is not None:  # slot j < N_t of this frame is slot j of the carried set
                assert torch.equal(ids[:tiny_cfg.num_temporal], state.track_id[0])
            state, prev = new_state, ids
