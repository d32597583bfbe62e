"""Query denoising: noisy label queries that never influence the normal queries."""

import numpy as np
import torch

from edge_omen.model.box import encode_boxes
from edge_omen.model.denoising import NOISE_SCALE, make_denoising
from edge_omen.model.losses import LossNorm, Targets, total_loss


def _targets(n, weights=None, annotated=None):
    c = np.c_[np.linspace(-20, 20, n), np.zeros(n), np.full(n, 0.8)]
    return Targets(torch.from_numpy(encode_boxes(c, np.tile([4.5, 1.9, 1.6], (n, 1)), np.zeros(n), np.zeros((n, 2)))),
                   torch.zeros(n, dtype=torch.long), torch.ones(n) if weights is None else torch.tensor(weights),
                   torch.zeros(n, 4, 2), torch.ones(n, 4, dtype=torch.bool), torch.arange(1, n + 1),
                   None if annotated is None else torch.tensor(annotated))


def test_queries_targets_and_noise_ranges():
    t = [_targets(3), _targets(1)]
    dn = make_denoising(t, groups=2, generator=torch.Generator().manual_seed(0))
    assert dn.anchors.shape == (2, 2 * 2 * 3, 11)
    assert dn.valid[0].all() and dn.valid[1].sum() == 4  # element 1: one label x (pos + neg) x 2 groups
    scale = torch.tensor(NOISE_SCALE)
    pos = dn.target[0] >= 0
    err = (dn.anchors[0] - t[0].boxes[dn.target[0].clamp(min=0)]).abs()
    assert (err[pos] <= scale + 1e-6).all()
    assert dn.target[0].tolist() == [0, 1, 2, -1, -1, -1] * 2


def test_pseudo_labels_and_weight_zero_labels_are_not_denoised():
    t = _targets(4, weights=[1.0, 0.0, 1.0, 1.0], annotated=[True, True, False, True])
    dn = make_denoising([t], groups=1)
    assert sorted(set(dn.target[0].tolist()) - {-1}) == [0, 3]
    assert make_denoising([_targets(2, weights=[0.0, 0.0])], groups=1) is None


def test_attention_mask_separates_groups_and_normal_queries():
    dn = make_denoising([_targets(2)], groups=2)  # Q = 8
    mask = dn.attention_mask(num_normal=3)
    assert mask.shape == (11, 11)
    assert mask[:3, 3:].all() and not mask[:3, :3].any()  # normal queries see only normal queries
    assert not mask[3:, :3].any()  # denoising queries see the normal ones
    assert not mask[3:7, 3:7].any() and mask[3:7, 7:].all()  # group 0 sees itself, not group 1


def test_normal_outputs_do_not_depend_on_denoising_queries(tiny_model, tiny_cfg, make_frame):
    model = tiny_model.eval()
    targets = [_targets(3), _targets(2)]
    dn = make_denoising(targets, groups=2)
    with torch.no_grad():
        a, state = model(make_frame(tiny_cfg))
        b, _ = model(make_frame(tiny_cfg), denoising=dn)
        a2, _ = model(make_frame(tiny_cfg, t=0.5), state)
        b2, _ = model(make_frame(tiny_cfg, t=0.5), state, denoising=dn)
    for x, y in ((a, b), (a2, b2)):
        for layer in range(len(x.boxes)):
            assert torch.allclose(x.boxes[layer], y.boxes[layer], atol=1e-5)
            assert torch.allclose(x.cls[layer], y.cls[layer], atol=1e-5)
        assert torch.allclose(x.trajectories, y.trajectories, atol=1e-5)
    assert len(b.dn_boxes) == tiny_cfg.num_decoder_layers and b.dn_boxes[0].shape == (2, dn.num_queries, 11)


def test_denoising_loss_is_normalised_by_the_whole_batch(tiny_model, tiny_cfg, make_frame):
    targets = [_targets(3), _targets(2)]
    dn = make_denoising(targets, groups=2)
    out, _ = tiny_model(make_frame(tiny_cfg), denoising=dn)
    norm = LossNorm.of(targets, dn_groups=2)
    assert norm.denoising == 2 * 5
    loss, parts = total_loss(out, targets, with_motion=False, norm=norm, denoising=dn)
    assert parts["dn_cls"] > 0 and parts["dn_box"] > 0
    loss.backward()
