"""The dense auxiliary head: targets where the labels project, a loss that reaches the encoder."""

import numpy as np
import torch

from edge_omen.model.auxiliary import _level_targets
from edge_omen.model.box import encode_boxes
from edge_omen.model.losses import Targets, total_loss


def test_heat_peak_and_depth_at_the_projected_centre(tiny_cfg, lidar2img):
    l2i = lidar2img(tiny_cfg, 2)  # camera 0 looks along +x
    centres = torch.tensor([[12.0, 0.0, 1.6], [8.0, 0.0, 1.6]])
    heat, peak, depth, ignore = _level_targets(centres, torch.tensor([2.0, 2.0]), torch.tensor([1.0, 0.0]), l2i,
                                               (8, 16), 4.0)
    assert peak[0].sum() == 1 and not peak[1].any()  # the weight-0 label draws no peak
    (v, u), = torch.nonzero(peak[0]).tolist()
    cam = l2i[0] @ torch.tensor([12.0, 0.0, 1.6, 1.0])
    assert abs((cam[0] / cam[2] + 0.5) / 4 - 0.5 - u) <= 0.5 and abs((cam[1] / cam[2] + 0.5) / 4 - 0.5 - v) <= 0.5
    assert torch.isclose(depth[0, v, u].exp(), cam[2], rtol=1e-4)
    assert ignore[0].any()  # around the weight-0 label the heat loss is switched off


def test_dense_loss_trains_the_encoder(tiny_model, tiny_cfg, make_frame):
    n = 3
    c = np.c_[np.array([10.0, 15.0, -12.0]), np.array([0.0, 2.0, -1.0]), np.full(n, 0.8)]
    t = Targets(torch.from_numpy(encode_boxes(c, np.tile([4.5, 1.9, 1.6], (n, 1)), np.zeros(n), np.zeros((n, 2)))),
                torch.zeros(n, dtype=torch.long), torch.ones(n), torch.zeros(n, 4, 2), torch.ones(n, 4, dtype=torch.bool),
                torch.arange(1, n + 1))
    out, _ = tiny_model(make_frame(tiny_cfg, batch=1), dense=True)
    loss, parts = total_loss(out, [t], with_motion=False)
    assert parts["dense_heat"] > 0 and parts["dense_depth"] > 0
    loss.backward()
    assert tiny_model.dense.net[0].weight.grad.abs().sum() > 0
    assert tiny_model.encoder.stages[0].down[0].weight.grad.abs().sum() > 0
    inference, _ = tiny_model(make_frame(tiny_cfg, batch=1))
    assert inference.dense == []  # inference never runs it
