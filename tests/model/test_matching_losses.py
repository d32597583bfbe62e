"""Hungarian matching and the losses: assignment, per-label weights, masked futures, normalisers."""

import numpy as np
import torch

from edge_omen.model.box import encode_boxes
from edge_omen.model.losses import LossNorm, Targets, detection_loss, motion_loss, total_loss
from edge_omen.model.matching import cost_matrix, focal_cost, hungarian
from edge_omen.model.sparse_drive import FrameOutput


def _boxes(centres):
    c = np.asarray(centres, float)
    return torch.from_numpy(encode_boxes(c, np.tile([4.5, 1.9, 1.6], (len(c), 1)), np.zeros(len(c)), np.zeros((len(c), 2))))


def _targets(centres, labels, weights, steps=4, future=None, valid=None):
    m = len(centres)
    return Targets(boxes=_boxes(centres), labels=torch.tensor(labels, dtype=torch.long),
                   weights=torch.tensor(weights, dtype=torch.float32),
                   future=torch.zeros(m, steps, 2) if future is None else future,
                   future_valid=torch.ones(m, steps, dtype=torch.bool) if valid is None else valid,
                   track_id=torch.arange(1, m + 1))


def _output(centres, n_classes=2, modes=3, steps=4, requires_grad=True):
    boxes = _boxes(centres)[None].clone().requires_grad_(requires_grad)  # (1, N, 11)
    n = boxes.shape[1]
    cls = torch.zeros(1, n, n_classes, requires_grad=requires_grad)
    quality = torch.zeros(1, n, 2, requires_grad=requires_grad)
    traj = torch.zeros(1, n, modes, steps, 2, requires_grad=requires_grad)
    logits = torch.zeros(1, n, modes, requires_grad=requires_grad)
    return FrameOutput(boxes=[boxes], cls=[cls], quality=[quality], feature=torch.zeros(1, n, 4),
                       score=torch.zeros(1, n), track_id=torch.zeros(1, n, dtype=torch.long),
                       keypoints=torch.zeros(1, n, 1, 3), mode_logits=logits, trajectories=traj,
                       motion_query=torch.zeros(1, n, 4))


def test_hungarian_pairs_nearest_boxes():
    preds = [[0, 0, 0], [10, 0, 0], [20, 5, 0], [-7, 3, 0]]
    gts = [[20.3, 5, 0], [0.2, 0, 0], [-7, 3.1, 0]]
    logits = torch.zeros(4, 1)
    rows, cols = hungarian(logits, _boxes(preds), torch.zeros(3, dtype=torch.long), _boxes(gts))
    pairs = dict(zip(cols.tolist(), rows.tolist()))
    assert pairs == {0: 2, 1: 0, 2: 3}


def test_cost_matrix_is_the_elementwise_definition():
    g = torch.Generator().manual_seed(1)
    logits, boxes = torch.randn(5, 3, generator=g), torch.randn(5, 11, generator=g)
    labels, gt = torch.tensor([2, 0]), torch.randn(2, 11, generator=g)
    cost = cost_matrix(logits, boxes, labels, gt)
    w = torch.tensor([2, 2, 2, .5, .5, .5, 0, 0, 0, 0, 0])
    for i in range(5):
        for j in range(2):
            p = logits[i, labels[j]].sigmoid()
            focal = 0.25 * (1 - p) ** 2 * -torch.log(p + 1e-8) - 0.75 * p ** 2 * -torch.log(1 - p + 1e-8)
            expect = 2 * focal + 0.25 * ((boxes[i] - gt[j]).abs() * w).sum()
            assert torch.isclose(cost[i, j], expect, atol=1e-5)
    assert focal_cost(logits, labels).shape == (5, 2)


def test_weight_zero_label_is_matched_but_adds_no_loss():
    preds = [[0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0]]
    out = _output(preds)
    t = _targets([[0.5, 0, 0], [20.5, 0, 0]], [0, 0], [1.0, 0.0])
    loss, _ = total_loss(out, [t], with_motion=True)
    loss.backward()
    _, matches = detection_loss(out, [t], LossNorm.of([t]))
    rows, cols = matches[0]
    assert dict(zip(cols.tolist(), rows.tolist())) == {0: 0, 1: 2}  # the weight-0 label claimed prediction 2
    for grad in (out.cls[0].grad, out.boxes[0].grad, out.quality[0].grad, out.trajectories.grad, out.mode_logits.grad):
        assert torch.all(grad[0, 2] == 0), "the prediction matched to a weight-0 label got a gradient"
    assert out.cls[0].grad[0, 0].abs().sum() > 0 and out.boxes[0].grad[0, 0].abs().sum() > 0
    assert out.cls[0].grad[0, 1].abs().sum() > 0  # unmatched: background

    # without the label at all, prediction 2 would be pushed to background
    out2 = _output(preds)
    loss2, _ = total_loss(out2, [_targets([[0.5, 0, 0]], [0], [1.0])], with_motion=True)
    loss2.backward()
    assert out2.cls[0].grad[0, 2].abs().sum() > 0


def test_label_weight_scales_its_terms():
    preds = [[0, 0, 0], [10, 0, 0]]
    parts = {}
    for w in (1.0, 2.0):
        out = _output(preds, requires_grad=False)
        t = _targets([[0.7, 0, 0]], [1], [w])
        det, _ = detection_loss(out, [t], LossNorm(detection=1.0, motion_steps=1.0, motion_agents=1.0))
        parts[w] = det
    assert torch.isclose(parts[2.0]["box"], 2 * parts[1.0]["box"])
    assert torch.isclose(parts[2.0]["cns"], 2 * parts[1.0]["cns"])


def test_motion_loss_takes_min_ade_mode_over_valid_steps_only():
    out = _output([[0, 0, 0]], modes=2, steps=4)
    with torch.no_grad():
        out.trajectories[0, 0, 0] = torch.tensor([[1.0, 0], [2, 0], [3, 0], [100, 0]])  # right except the last step
        out.trajectories[0, 0, 1] = torch.tensor([[0.0, 1], [0, 2], [0, 3], [4, 0]])
    future = torch.tensor([[[1.0, 0], [2, 0], [3, 0], [4, 0]]])
    valid = torch.tensor([[True, True, True, False]])  # the last step is masked
    t = _targets([[0, 0, 0]], [0], [1.0], future=future, valid=valid)
    matches = [(torch.tensor([0]), torch.tensor([0]))]
    m = motion_loss(out, [t], matches, LossNorm.of([t]))
    assert m["motion_reg"].item() == 0.0  # mode 0 is exact on every valid step
    m["motion_cls"].backward()
    assert out.mode_logits.grad[0, 0, 0] < 0 < out.mode_logits.grad[0, 0, 1]  # mode 0 pushed up, mode 1 down


def test_no_valid_future_no_motion_loss():
    out = _output([[0, 0, 0]])
    t = _targets([[0, 0, 0]], [0], [1.0], valid=torch.zeros(1, 4, dtype=torch.bool))
    m = motion_loss(out, [t], [(torch.tensor([0]), torch.tensor([0]))], LossNorm.of([t]))
    assert m["motion_reg"].item() == 0.0 and m["motion_cls"].item() == 0.0


def test_empty_frame_is_all_background():
    out = _output([[0, 0, 0], [5, 0, 0]])
    loss, parts = total_loss(out, [Targets.empty(4)], with_motion=True)
    assert parts["box"] == 0.0 and parts["cls"] > 0 and torch.isfinite(loss)


def test_a_carried_slot_keeps_its_track_over_a_nearer_fresh_query():
    from edge_omen.model.matching import forced_pairs, matched_keys, track_keys

    # slot 0 is a carried instance that was matched to label track 7 last frame; slot 2 is a fresh query
    # sitting right on this frame's box of track 7: free matching gives the object to slot 2
    preds = [[3, 0, 0], [30, 0, 0], [0, 0, 0]]
    gts = [[0, 0, 0], [30.2, 0, 0]]
    logits, labels = torch.zeros(3, 1), torch.zeros(2, dtype=torch.long)
    rows, cols = hungarian(logits, _boxes(preds), labels, _boxes(gts))
    assert dict(zip(cols.tolist(), rows.tolist()))[0] == 2
    keys = track_keys(torch.tensor([7, 9]), torch.tensor([True, True]))
    assert keys.tolist() == [14, 18]
    carried = torch.tensor([[14, -1]])  # (B=1, N_t=2): the previous frame's matched key per carried slot
    forced = forced_pairs(carried, torch.tensor([True]), [keys])
    assert [t.tolist() for t in forced[0]] == [[0], [0]]
    rows, cols = hungarian(logits, _boxes(preds), labels, _boxes(gts), forced[0])
    assert dict(zip(cols.tolist(), rows.tolist())) == {0: 0, 1: 1}
    # a reset bank (carried invalid) forces nothing; matched_keys writes back what each slot took
    assert forced_pairs(carried, torch.tensor([False]), [keys])[0][0].numel() == 0
    assert matched_keys([(rows, cols)], [keys], 3).tolist() == [[14, 18, -1]]
    # a label set's track 7 is not the annotation's track 7
    assert track_keys(torch.tensor([7]), torch.tensor([False])).tolist() == [15]


def test_one_to_many_gives_each_label_its_k_nearest_predictions_and_each_prediction_one_label():
    from edge_omen.model.matching import one_to_many

    preds = [[0, 0, 0], [0.3, 0, 0], [0.6, 0, 0], [20, 0, 0], [20.4, 0, 0], [50, 0, 0]]
    gts = [[0.1, 0, 0], [20.1, 0, 0]]
    logits, labels = torch.zeros(6, 1), torch.zeros(2, dtype=torch.long)
    rows, cols = one_to_many(logits, _boxes(preds), labels, _boxes(gts), k=2)
    pairs = sorted(zip(cols.tolist(), rows.tolist()))
    assert pairs == [(0, 0), (0, 1), (1, 3), (1, 4)]  # the far query stays background
    assert [t.tolist() for t in one_to_many(logits, _boxes(preds), labels, _boxes(gts), k=1)] == \
        [t.tolist() for t in hungarian(logits, _boxes(preds), labels, _boxes(gts))]
    # a forced (carried) slot takes one copy of its label even when far
    rows, cols = one_to_many(logits, _boxes(preds), labels, _boxes(gts), k=2,
                             forced=(torch.tensor([5]), torch.tensor([0])))
    assert sorted(zip(cols.tolist(), rows.tolist())) == [(0, 0), (0, 5), (1, 3), (1, 4)]


def test_one_to_many_divides_the_matched_terms_by_k():
    out = _output([[0, 0, 0], [0.2, 0, 0], [30, 0, 0]], n_classes=1)
    targets = [_targets([[0.1, 0, 0]], [0], [1.0])]
    norm = LossNorm.of(targets)
    one, m1 = detection_loss(out, targets, norm, assign_k=1)
    two, m2 = detection_loss(out, targets, norm, assign_k=2)
    assert len(m1[0][0]) == 1 and sorted(m2[0][0].tolist()) == [0, 1]
    # both matched boxes are 0.1 m off: the mean of the two equals the one, so the box term is unchanged
    assert torch.isclose(one["box"], two["box"], atol=1e-6)
