import math

import pytest
import torch

from edge_omen.model.aggregation import camera_strips, project_points
from edge_omen.model.box import BOX_DIM
from edge_omen.model.config import ModelConfig, preset
from edge_omen.errors import BadInput



def test_forward_shapes(tiny_model, tiny_cfg, make_frame):
    cfg = tiny_cfg
    out, state = tiny_model(make_frame(cfg, batch=2, n_cam=3))
    b, n, c = 2, cfg.num_anchors, 2
    assert len(out.boxes) == len(out.cls) == len(out.quality) == cfg.num_decoder_layers
    assert out.boxes[-1].shape == (b, n, BOX_DIM) and out.cls[-1].shape == (b, n, c)
    assert out.quality[-1].shape == (b, n, 2)
    assert out.keypoints.shape == (b, n, cfg.num_points, 3)
    assert out.mode_logits.shape == (b, n, cfg.num_modes)
    assert out.trajectories.shape == (b, n, cfg.num_modes, cfg.future_steps, 2)
    assert out.motion_query.shape == (b, n, cfg.embed_dim)
    assert out.track_id.shape == (b, n) and out.score.shape == (b, n)
    assert ((out.score >= 0) & (out.score <= 1)).all()
    assert state.feature.shape == (b, cfg.num_temporal, cfg.embed_dim)
    assert state.hist_feature.shape == (b, cfg.num_temporal, cfg.history_length, cfg.embed_dim)
    # the second frame runs with carried instances, with and without the motion head
    out2, _ = tiny_model(make_frame(cfg, batch=2, n_cam=3, t=0.5), state, with_motion=False)
    assert out2.trajectories is None and out2.boxes[-1].shape == (b, n, BOX_DIM)


def test_backward_reaches_every_parameter(tiny_model, tiny_cfg, make_frame):
    out, state = tiny_model(make_frame(tiny_cfg))
    out, _ = tiny_model(make_frame(tiny_cfg, t=0.5), state)  # temporal attention runs on the second frame
    loss = sum(x.square().mean() for x in out.boxes + out.cls + out.quality)
    loss = loss + out.trajectories.square().mean() + out.mode_logits.square().mean()
    loss.backward()
    missing = [n for n, p in tiny_model.named_parameters() if p.grad is None]
    assert missing and all(n.startswith("dense.") for n in missing)  # the training-only head was not run


def test_projection_of_a_known_point(tiny_cfg, lidar2img):
    cfg = tiny_cfg
    l2i = lidar2img(cfg, 2)[None]  # camera 0 looks along +x, camera 1 along -x
    pts = torch.tensor([[[[10.0, 0.0, 1.6], [-10.0, 0.0, 1.6]]]])  # (1, 1, 2, 3)
    grid, in_front = project_points(pts, l2i, (cfg.image_height, cfg.image_width))
    assert in_front[0, 0, 0, 0] and not in_front[0, 0, 0, 1]
    assert in_front[0, 1, 0, 1] and not in_front[0, 1, 0, 0]
    # straight ahead at camera height: the principal point, i.e. the image centre up to the 5-degree tilt
    u = (grid[0, 0, 0, 0, 0] + 1) / 2 * cfg.image_width - 0.5
    v = (grid[0, 0, 0, 0, 1] + 1) / 2 * cfg.image_height - 0.5
    f = cfg.image_width / 2
    assert u == pytest.approx(cfg.image_width / 2, abs=1e-3)
    assert v == pytest.approx(cfg.image_height / 2 - f * math.tan(0.05), abs=1e-2)


def test_config_round_trip_and_validation():
    tiny = preset("tiny")
    d = tiny.to_dict()
    assert ModelConfig.from_dict(d) == tiny
    with pytest.raises(BadInput):
        ModelConfig.from_dict({**d, "bogus": 1})
    with pytest.raises(BadInput):
        ModelConfig(num_temporal=200).validate()


def test_default_model_size():
    from edge_omen.model import SparseDrive

    model = SparseDrive(ModelConfig(), ["car"])
    n = sum(p.numel() for p in model.parameters())
    assert 1e6 < n < 4e6  # "a few MB" shipped as float16


def test_aggregation_weights_cover_only_visible_samples(tiny_cfg, lidar2img):
    import torch.nn as nn

    from edge_omen.model.aggregation import DeformableAggregation

    import dataclasses

    tiny_cfg = dataclasses.replace(tiny_cfg, fpn_channels=tiny_cfg.embed_dim)
    torch.manual_seed(0)
    agg = DeformableAggregation(tiny_cfg)
    agg.output_proj = nn.Identity()
    d = tiny_cfg.embed_dim
    box = torch.zeros(1, 2, 11)
    box[0, 0, :3] = torch.tensor([10.0, 0.0, 1.0])  # in front of camera 0 only
    box[0, 1, :3] = torch.tensor([0.0, 0.0, 60.0])  # above every camera: seen by none
    box[..., 3:6] = 0.0
    box[..., 7] = 1.0
    maps = [torch.ones(2, tiny_cfg.fpn_channels, 8, 16) for _ in tiny_cfg.fpn_levels]  # features all 1
    feature = torch.zeros(1, 2, d)
    out = agg(feature, box, torch.zeros(1, 2, d), camera_strips(maps, 2), lidar2img(tiny_cfg, 2)[None],
              (tiny_cfg.image_height, tiny_cfg.image_width))
    # all-ones features: the output is the sum of weights per group = 1 where something is visible, 0 where not
    assert torch.allclose(out[0, 0], torch.ones(tiny_cfg.fpn_channels), atol=1e-4)
    assert torch.allclose(out[0, 1], torch.zeros(tiny_cfg.fpn_channels), atol=1e-6)


def _all_cameras_forward():
    """The formula the aggregation replaced, from its bench (bench/aggregation_speed.py)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "bench" / "aggregation_speed.py"
    spec = importlib.util.spec_from_file_location("bench_aggregation_speed", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.all_cameras_forward


def test_sampling_only_the_cameras_that_see_gives_the_all_camera_result(tiny_cfg, lidar2img):
    """Six 90-degree cameras 60 degrees apart overlap, so keypoints are seen by two cameras, one or none."""
    from edge_omen.model.aggregation import DeformableAggregation

    torch.manual_seed(0)
    agg = DeformableAggregation(tiny_cfg).eval()
    torch.nn.init.normal_(agg.weights_fc.weight, std=0.5)  # weights that differ per camera, level and point
    b, n, d, c = 2, 40, tiny_cfg.embed_dim, 6
    yaw = torch.rand(b, n) * 2 * math.pi
    dist = 4 + torch.rand(b, n) * 30
    box = torch.zeros(b, n, BOX_DIM)
    box[..., 0], box[..., 1], box[..., 2] = dist * torch.cos(yaw), dist * torch.sin(yaw), 0.8
    box[..., 3:6] = torch.log(torch.tensor([4.5, 1.9, 1.6]))
    box[..., 6], box[..., 7] = torch.sin(yaw), torch.cos(yaw)
    box[:, 0, :3] = torch.tensor([0.0, 0.0, 60.0])  # above every camera: seen by none
    feature = torch.randn(b, n, d, requires_grad=True)
    embed = torch.randn(b, n, d)
    maps = [torch.randn(b * c, tiny_cfg.fpn_channels, tiny_cfg.image_height // s, tiny_cfg.image_width // s,
                        requires_grad=True) for s in tiny_cfg.fpn_levels]
    l2i = lidar2img(tiny_cfg, c)[None].repeat(b, 1, 1, 1)
    hw = (tiny_cfg.image_height, tiny_cfg.image_width)
    ref = _all_cameras_forward()(agg, feature, box, embed, maps, l2i, hw)
    counts = project_points(agg.keypoints(box, feature), l2i, hw)[1].sum(dim=1)
    assert (counts == 2).any() and (counts == 1).any() and (counts == 0).any()  # the case is the real one
    out = agg(feature, box, embed, camera_strips(maps, c), l2i, hw)
    assert torch.allclose(out, ref, atol=1e-4)  # float32 rounding of coordinates in a wider image
    g_ref = torch.autograd.grad((ref ** 2).sum(), [feature, *maps])
    g_out = torch.autograd.grad((out ** 2).sum(), [feature, *maps])
    for a, e in zip(g_out, g_ref):
        assert torch.allclose(a, e, atol=1e-4, rtol=1e-4)
