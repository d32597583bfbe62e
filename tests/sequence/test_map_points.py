"""The recorded map as points: on its lines, 2 m apart, with their directions, moved into an ego frame."""

import numpy as np

from edge_omen.sequence.map_points import MAP_SPACING_M, keyframe_points, lane_points, pad_points, points_in_ego
from edge_omen.sequence.records import Keyframe, Lane, LaneMap, Pose

MAP = LaneMap((Lane(1, "lane", ((0.0, 0.0), (100.0, 0.0))),  # along +x
               Lane(2, "lane", ((50.0, 0.0), (50.0, 40.0))),  # turning off it to the left at x = 50
               Lane(3, "crosswalk", ((20.0, -4.0), (20.0, 6.0)))))


def test_map_points_lie_on_the_lines_every_two_metres_with_their_direction():
    pts = lane_points(MAP)
    assert pts.shape == (51 + 21 + 6, 5)
    first = pts[:51]
    assert np.allclose(first[:, 0], np.arange(51) * MAP_SPACING_M) and np.allclose(first[:, 1], 0.0)
    assert np.allclose(first[:, 2:4], (1.0, 0.0)) and not first[:, 4].any()
    assert np.allclose(pts[51:72, 2:4], (0.0, 1.0)) and np.allclose(pts[51:72, 0], 50.0)
    assert pts[72:, 4].all()  # the crosswalk is a walkway


def test_points_in_ego_move_turn_and_keep_the_nearest_within_range():
    pts = lane_points(MAP)
    ego = Pose.from_xy_yaw(50.0, 0.0, np.pi / 2).matrix()  # at the junction, facing +y (up the turn)
    near = points_in_ego(pts, ego, max_range=10.0)
    assert (np.hypot(near[:, 0], near[:, 1]) <= 10.0 + 1e-6).all()
    assert np.all(np.diff(np.hypot(near[:, 0], near[:, 1])) >= -1e-6)  # nearest first
    up = near[(near[:, 2] > 0.99)]  # the turn runs straight ahead of the ego now: tangent (1, 0)
    assert len(up) and np.allclose(up[:, 1], 0.0, atol=1e-9) and (up[:, 0] >= -1e-6).all()
    across = near[np.isclose(near[:, 3], -1.0)]  # the main lane runs from the ego's left to its right
    assert len(across) and np.allclose(across[:, 0], 0.0, atol=1e-9)
    assert len(points_in_ego(pts, ego, max_range=10.0, limit=3)) == 3
    pad, valid = pad_points([near[:4], None])
    assert pad.shape == (2, 4, 5) and valid.tolist() == [[True] * 4, [False] * 4]


def test_a_keyframe_without_a_map_has_no_points():
    kf = Keyframe(0, 0, {}, {}, {}, Pose.from_xy_yaw(50.0, 0.0, 0.0), None)
    assert keyframe_points(kf, 60.0) is None
    kf.lane_map = MAP
    assert np.allclose(keyframe_points(kf, 60.0), points_in_ego(lane_points(MAP), kf.ego_pose.matrix(), 60.0))
