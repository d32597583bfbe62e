import numpy as np
import pytest
import torch

from edge_omen.model.decoder import PRIOR_LOGIT


def test_old_class_outputs_unchanged_right_after_expansion(tiny_model, tiny_cfg, make_frame):
    model = tiny_model.eval()
    with torch.no_grad():  # like a trained model: old classes above the new class's prior of 0.01
        for layer in model.layers:
            layer.refine.cls[-1].bias.fill_(-2.0)
    frames = [make_frame(tiny_cfg, t=0.5 * i, seed=i) for i in range(2)]
    with torch.no_grad():
        before, state = model(frames[0])
        before2, _ = model(frames[1], state)
        anchors = np.full((1, tiny_cfg.num_modes, tiny_cfg.future_steps, 2), 0.5, np.float32)
        model.expand_classes(["truck"], motion_anchors=anchors)
        after, state = model(frames[0])
        after2, _ = model(frames[1], state)
    assert model.classes == ["car", "pedestrian", "truck"]
    for b, a in ((before, after), (before2, after2)):
        for layer in range(len(b.boxes)):
            assert torch.equal(b.boxes[layer], a.boxes[layer])
            assert torch.equal(b.quality[layer], a.quality[layer])
            assert torch.equal(b.cls[layer], a.cls[layer][..., :2])
            assert torch.all(a.cls[layer][..., 2] == PRIOR_LOGIT)  # new rows: bias only
        assert torch.equal(b.keypoints, a.keypoints)
        assert torch.equal(b.motion_query, a.motion_query)
        assert torch.equal(b.trajectories, a.trajectories)
        assert torch.equal(b.mode_logits, a.mode_logits)
    assert torch.equal(model.motion.anchors[2], torch.as_tensor(anchors[0]))
    assert all(layer.refine.cls[-1].out_features == 3 for layer in model.layers)


def test_untrained_model_detection_outputs_unchanged(tiny_model, tiny_cfg, make_frame):
    """Even where old classes sit at the prior (untrained), every per-instance detection output is equal.

    (Only what is *ranked* by the max score over all classes, e.g. which instances the bank carries, can
    differ, and only for instances whose old-class probabilities are all below 0.01.)"""
    model = tiny_model.eval()
    frame = make_frame(tiny_cfg)
    with torch.no_grad():
        before, _ = model(frame)
        model.expand_classes(["truck"])
        after, _ = model(frame)
    for layer in range(len(before.boxes)):
        assert torch.equal(before.boxes[layer], after.boxes[layer])
        assert torch.equal(before.cls[layer], after.cls[layer][..., :2])
    assert torch.equal(before.keypoints, after.keypoints)


def test_expansion_refuses_known_or_duplicate_classes(tiny_model):
    with pytest.raises(ValueError):
        tiny_model.expand_classes(["car"])
    with pytest.raises(ValueError):
        tiny_model.expand_classes(["bus", "bus"])
    with pytest.raises(ValueError):
        tiny_model.expand_classes(["bus"], motion_anchors=np.zeros((1, 2, 2, 2)))


def test_new_class_can_learn(tiny_model, tiny_cfg, make_frame):
    tiny_model.expand_classes(["bus"])
    out, _ = tiny_model(make_frame(tiny_cfg))
    out.cls[-1][..., 2].sum().backward()
    assert tiny_model.layers[-1].refine.cls[-1].weight.grad[2].abs().sum() > 0
