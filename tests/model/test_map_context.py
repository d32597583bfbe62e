"""The motion head's map context: the recorded map's lanes and walkways along each mode's anchor path."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from edge_omen.errors import BadInput
from edge_omen.model import SparseDrive
from edge_omen.model.box import BOX_DIM, COS_YAW, SIN_YAW
from edge_omen.model.map_context import REACH_M, MapContext
from edge_omen.sequence.map_points import lane_points, pad_points, points_in_ego
from edge_omen.sequence.records import Lane, LaneMap, Pose

MAP = LaneMap((Lane(1, "lane", ((0.0, 0.0), (100.0, 0.0))),  # along +x
               Lane(2, "lane", ((50.0, 0.0), (50.0, 40.0))),  # turning off it to the left at x = 50
               Lane(3, "crosswalk", ((20.0, -4.0), (20.0, 6.0)))))


def _agent(yaw: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    box = torch.zeros(1, 1, BOX_DIM)
    box[..., SIN_YAW], box[..., COS_YAW] = np.sin(yaw), np.cos(yaw)
    return box, box[..., SIN_YAW], box[..., COS_YAW]


def test_features_give_the_offset_and_direction_of_the_nearest_lane_in_the_agents_frame(tiny_cfg):
    cfg = replace(tiny_cfg, map_context_points=2, future_steps=4)
    ctx = MapContext(cfg)
    assert ctx.steps == [1, 3]
    pts = torch.from_numpy(points_in_ego(lane_points(MAP), np.eye(4), 200.0))[None]
    valid = torch.ones(pts.shape[:2], dtype=torch.bool)
    box, sin, cos = _agent()  # at the origin on lane 1, facing +x
    paths = torch.zeros(1, 1, 2, 4, 2)
    paths[0, 0, 0, :, 0] = torch.tensor([10.0, 20.0, 30.0, 41.5])  # straight on
    paths[0, 0, 1, :, :] = torch.tensor([[10.0, 0.0], [30.0, 3.0], [48.0, 10.0], [49.0, 21.0]])  # bending left
    f = ctx.features(paths, box, sin, cos, pts, valid)  # (1, 1, K=2, S=2, kinds, 6)
    straight_end = f[0, 0, 0, 1, 0]
    assert straight_end[:2].tolist() == pytest.approx([0.5 / REACH_M, 0.0])  # the next point, at x = 42
    assert straight_end[2:4].tolist() == pytest.approx([1.0, 0.0]) and straight_end[5] == 1.0
    left_end = f[0, 0, 1, 1, 0]  # (49, 21): one metre right of the turn, which runs up (+y)
    assert left_end[:2].tolist() == pytest.approx([1.0 / REACH_M, -1.0 / REACH_M])
    assert left_end[2:4].tolist() == pytest.approx([0.0, 1.0], abs=1e-6)
    assert f[0, 0, 0, 0, 1, 5] == 1.0 and f[0, 0, 0, 1, 1].abs().max() == 0  # the crosswalk: at x = 20, not 41.5
    # the same scene turned with the agent: features in the agent's frame do not change
    yaw = 0.7
    rot = torch.tensor([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]], dtype=torch.float32)
    turned = pts.clone()
    turned[..., :2], turned[..., 2:4] = pts[..., :2] @ rot.T, pts[..., 2:4] @ rot.T
    box2, sin2, cos2 = _agent(yaw)
    f2 = ctx.features(paths @ rot.T, box2, sin2, cos2, turned, valid)
    assert torch.allclose(f, f2, atol=1e-4)
    # without a map, or beyond reach: nothing is present
    assert ctx.features(paths, box, sin, cos, None, None).abs().max() == 0
    far = paths + torch.tensor([0.0, 500.0])
    assert ctx.features(far, box, sin, cos, pts, valid).abs().max() == 0


def test_a_model_given_the_map_forecasts_what_it_did_until_trained(tiny_model, tiny_cfg, make_frame):
    cfg = replace(tiny_cfg, map_context_points=3)
    with_map = SparseDrive(cfg, tiny_model.classes, anchors=tiny_model.bank.anchor,
                           motion_anchors=tiny_model.motion.anchors)
    missing, unexpected = with_map.load_state_dict(tiny_model.state_dict(), strict=False)
    assert not unexpected and missing and all(m.startswith("motion.map_context.") for m in missing)
    frame = make_frame(tiny_cfg, batch=2)
    pts = points_in_ego(lane_points(MAP), Pose.from_xy_yaw(30.0, 1.0, 0.1).matrix(), cfg.max_range_m)
    frame.map_points, frame.map_valid = (torch.from_numpy(a) for a in pad_points([pts, None]))
    before, _ = tiny_model.eval()(frame)
    after, _ = with_map.eval()(frame)
    assert torch.equal(before.trajectories, after.trajectories) and torch.equal(before.mode_logits, after.mode_logits)
    with torch.no_grad():
        with_map.motion.map_context.mlp[-1].weight.normal_()
    with_map.train()
    out, _ = with_map(frame.select([0]))
    assert not torch.allclose(out.mode_logits, after.mode_logits[:1])
    (out.trajectories.square().mean() + out.mode_logits.square().mean()).backward()
    assert with_map.motion.map_context.mlp[0].weight.grad.abs().sum() > 0
    assert with_map.map_range_m == cfg.max_range_m and tiny_model.map_range_m is None


def test_map_points_beyond_the_path_are_refused(tiny_cfg, tiny_model):
    with pytest.raises(BadInput, match="map_context_points"):
        replace(tiny_cfg, map_context_points=tiny_cfg.future_steps + 1).validate()
    tiny_model.set_motion_context(map_points=2)
    assert tiny_model.cfg.map_context_points == 2 and tiny_model.motion.map_context is not None
    assert tiny_model.motion.context is None  # the other part is left as it was
    tiny_model.set_motion_context(map_points=0, mode_points=1)
    assert tiny_model.motion.map_context is None and tiny_model.motion.context is not None
    with pytest.raises(BadInput, match="map_context_points"):
        tiny_model.set_motion_context(map_points=99)
    assert tiny_model.cfg.map_context_points == 0  # refused: nothing changed
