"""The motion head's scene context: image features sampled along each mode's anchor path."""

from dataclasses import replace

import pytest
import torch

from edge_omen.errors import BadInput
from edge_omen.model import SparseDrive
from edge_omen.model.aggregation import camera_strips
from edge_omen.model.box import BOX_DIM, COS_YAW, Z
from edge_omen.model.mode_context import ModeContext, path_steps


def test_path_steps_are_even_and_end_at_the_last_step():
    assert path_steps(12, 3) == [3, 7, 11]
    assert path_steps(12, 1) == [11]
    assert path_steps(12, 12) == list(range(12))
    assert path_steps(4, 3) == [0, 2, 3]


def test_a_model_given_context_forecasts_what_it_did_until_trained(tiny_model, tiny_cfg, make_frame):
    cfg = replace(tiny_cfg, mode_context_points=2)
    torch.manual_seed(1)
    with_context = SparseDrive(cfg, tiny_model.classes, anchors=tiny_model.bank.anchor,
                               motion_anchors=tiny_model.motion.anchors)
    missing, unexpected = with_context.load_state_dict(tiny_model.state_dict(), strict=False)
    assert not unexpected and missing and all(m.startswith("motion.context.") for m in missing)
    frames = [make_frame(tiny_cfg, t=0.5 * i, seed=i) for i in range(2)]
    outs = []
    for model in (tiny_model.eval(), with_context.eval()):
        state = None
        for frame in frames:
            out, state = model(frame, state)
        outs.append(out)
    assert torch.equal(outs[0].trajectories, outs[1].trajectories)
    assert torch.equal(outs[0].mode_logits, outs[1].mode_logits)
    # trained (here: any non-zero projection), the context moves the forecasts, and gradients reach it
    with torch.no_grad():
        with_context.motion.context.proj.weight.normal_()
    with_context.train()
    out, _ = with_context(frames[0])
    assert not torch.allclose(out.mode_logits, outs[1].mode_logits)
    (out.trajectories.square().mean() + out.mode_logits.square().mean()).backward()
    ctx = with_context.motion.context
    assert ctx.proj.weight.grad is not None and ctx.proj.weight.grad.abs().sum() > 0


def test_samples_the_camera_that_sees_the_path_and_flags_the_rest(tiny_cfg, lidar2img):
    cfg = replace(tiny_cfg, mode_context_points=2, future_steps=4)
    ctx = ModeContext(cfg)
    h, w, f = cfg.image_height, cfg.image_width, cfg.fpn_channels
    n_cam = 2  # camera 0 looks along +x, camera 1 along -x
    # every level: camera 0's map holds 1.0 in channel 0, camera 1's 3.0; other channels 0
    maps = []
    for stride in (4, 8):
        m = torch.zeros(n_cam, f, h // stride, w // stride)
        m[0, 0], m[1, 0] = 1.0, 3.0
        maps.append(m)
    strips = camera_strips(maps, n_cam)
    box = torch.zeros(1, 2, BOX_DIM)
    box[..., COS_YAW] = 1.0
    box[..., Z] = 1.6
    box[0, 1, 0] = 1.0  # agent 1 one metre ahead of the ego
    paths = torch.zeros(1, 2, 1, 4, 2)  # one mode each
    paths[0, 0, 0, :, 0] = torch.tensor([-5.0, -10.0, -15.0, -20.0])  # agent 0 drives behind the ego
    paths[0, 1, 0, :, 0] = torch.tensor([5.0, 10.0, 15.0, 20.0])  # agent 1 ahead
    paths[0, 1, 0, 3, 1] = 100.0  # ... except its last step, far to the left, 100 m at 21 m ahead: no camera
    features, seen = ctx.sample(paths, box, strips, lidar2img(cfg, n_cam)[None], (h, w))
    assert features.shape == (1, 2, 1, 2, f) and seen.shape == (1, 2, 1, 2)
    assert ctx.steps == [1, 3]
    assert seen.tolist() == [[[[True, True]], [[True, False]]]]
    assert features[0, 0, 0, :, 0].tolist() == pytest.approx([3.0, 3.0])  # behind: camera 1
    assert features[0, 1, 0, 0, 0].item() == pytest.approx(1.0)  # ahead: camera 0
    assert features[0, 1, 0, 1].abs().max().item() == 0.0  # unseen: zeros
    assert features[..., 1:].abs().max().item() == 0.0


def test_context_points_beyond_the_path_are_refused(tiny_cfg):
    with pytest.raises(BadInput, match="mode_context_points"):
        replace(tiny_cfg, mode_context_points=tiny_cfg.future_steps + 1).validate()
