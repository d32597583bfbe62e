"""Keypoint voting on hand-made geometry: projection, majority, duplicates, confirmed tracks, other views."""

from __future__ import annotations

import math

import numpy as np

from edge_omen.continual.voting import count_inside, filter_frame, filter_sequence, project_keypoints, weight

from continual_geometry import camera, ego_point_at_pixel, proposal, rect_mask


def test_keypoints_land_where_computed_by_hand(cam):
    # optical (x, y, z) = (-y_ego, -z_ego, x_ego); u = 100 x / z + 50, v = 100 y / z + 40
    pts = np.array([[10.0, -1.0, -0.5],   # -> (1, 0.5, 10): u 60, v 45
                    [20.0, 2.0, 1.0],     # -> (-2, -1, 20): u 40, v 35
                    [4.0, 0.0, 0.0],      # -> centre: u 50, v 40
                    [-5.0, 0.0, 0.0],     # behind the camera
                    [10.0, -10.0, 0.0],   # u = 150: right of the image
                    [10.0, 0.0, -4.5]])   # v = 85: below the image
    px = project_keypoints(pts, cam)
    assert px.tolist() == [[60, 45], [40, 35], [50, 40], [-1, -1], [-1, -1], [-1, -1]]
    # a camera at (1, 2, 0) looking left (+y): ego (1, 7, 0) is 5 m straight ahead of it, and ego +x is
    # its right, so (2, 7, 0) is 1 m right of the axis at 5 m: u = 100 * 1 / 5 + 50 = 70
    left = camera("CAM_LEFT", yaw=math.pi / 2, at=(1.0, 2.0, 0.0))
    assert project_keypoints(np.array([[1.0, 7.0, 0.0], [2.0, 7.0, 0.0]]), left).tolist() == [[50, 40], [70, 40]]


def test_pixel_centres_are_at_integer_coordinates(cam):
    # (59.6, 44.6) is nearest to pixel (60, 45); (59.4, 44.4) to pixel (59, 44)
    px = project_keypoints(np.array([ego_point_at_pixel(59.6, 44.6, 10.0), ego_point_at_pixel(59.4, 44.4, 10.0)]), cam)
    assert px.tolist() == [[60, 45], [59, 44]]
    mask = rect_mask("car", 60, 45, 61, 46)  # exactly pixel (60, 45)
    assert count_inside(px, mask) == 1


def _points(pixels, depth=10.0, cam_yaw=0.0):
    return [ego_point_at_pixel(u, v, depth, cam_yaw) for u, v in pixels]


def test_majority_outside_every_mask_gets_weight_zero(cam):
    mask = rect_mask("car", 40, 30, 60, 50)
    inside, outside = [(45, 35)] * 7, [(5, 5)] * 6
    kept = filter_frame([proposal(_points(inside + outside))], {"CAM_FRONT": [mask]}, {"CAM_FRONT": cam}, set())
    assert [v.decision for v in kept] == ["accepted"] and kept[0].best == 7 and weight(kept[0]) == 1.0
    half = filter_frame([proposal(_points(inside[:6] + outside + [(5, 6)]))], {"CAM_FRONT": [mask]},
                        {"CAM_FRONT": cam}, set())
    assert [v.decision for v in half] == ["zero"] and half[0].best == 6 and weight(half[0]) == 0.0  # 6 of 13
    behind = filter_frame([proposal(_points(inside, depth=-10.0) + _points(outside))], {"CAM_FRONT": [mask]},
                          {"CAM_FRONT": cam}, set())
    assert behind[0].decision == "zero"  # mirrored through the camera: behind it counts as outside


def test_a_mask_of_another_class_does_not_confirm(cam):
    votes = filter_frame([proposal(_points([(45, 35)] * 13))], {"CAM_FRONT": [rect_mask("pedestrian", 40, 30, 60, 50)]},
                         {"CAM_FRONT": cam}, set())
    assert votes[0].decision == "zero"


def test_two_proposals_for_one_object_with_iou_zero_only_the_more_confident_survives(cam):
    mask = rect_mask("car", 30, 25, 70, 55)
    pix = [(35 + 2 * i, 30 + 2 * i) for i in range(13)]
    near = proposal(_points(pix, depth=10.0), track_id=1, score=0.6, center=(10.0, 0.0, 0.0))
    far = proposal(_points(pix, depth=25.0), track_id=2, score=0.8, center=(25.0, 0.0, 0.0))  # 15 m behind: IoU 0
    alone = filter_frame([near], {"CAM_FRONT": [mask]}, {"CAM_FRONT": cam}, set())
    assert alone[0].decision == "accepted"  # on its own the near one would pass
    both = filter_frame([near, far], {"CAM_FRONT": [mask]}, {"CAM_FRONT": cam}, set())
    assert [v.decision for v in both] == ["zero", "accepted"]  # the more confident (far) claims the mask
    assert both[1].masks == (("CAM_FRONT", 0),) and both[0].masks == ()


def test_a_confirmed_track_skips_the_test_but_consumes_its_mask(cam):
    mask = rect_mask("car", 30, 25, 70, 55)
    inside = _points([(40, 40)] * 13)
    confirmed = proposal(inside, track_id=7, score=0.9)
    duplicate = proposal(_points([(41, 41)] * 13, depth=20.0), track_id=8, score=0.7)
    votes = filter_frame([confirmed, duplicate], {"CAM_FRONT": [mask]}, {"CAM_FRONT": cam}, {7})
    assert [v.decision for v in votes] == ["skipped", "zero"]
    assert votes[0].masks == (("CAM_FRONT", 0),) and weight(votes[0]) == 1.0
    occluded = filter_frame([proposal(_points([(5, 5)] * 13), track_id=7)], {"CAM_FRONT": []}, {"CAM_FRONT": cam}, {7})
    assert occluded[0].decision == "skipped" and occluded[0].masks == ()  # no mask at all: still kept


def test_a_matched_mask_is_removed_in_every_view_of_the_object():
    front, left = camera("CAM_FRONT"), camera("CAM_LEFT", yaw=math.pi / 2)
    cams = {"CAM_FRONT": front, "CAM_LEFT": left}
    # the object straddles both views: 8 keypoints in the front view's mask, 5 in the left view's, 4 of them on its mask
    a = proposal(_points([(45, 40)] * 8) + _points([(60, 40)] * 4 + [(5, 5)], cam_yaw=math.pi / 2), score=0.9)
    # a less confident duplicate seen only in the left view, on the same mask there
    b = proposal(_points([(62, 42)] * 13, depth=15.0, cam_yaw=math.pi / 2), track_id=2, score=0.5)
    masks = {"CAM_FRONT": [rect_mask("car", 40, 30, 60, 50)], "CAM_LEFT": [rect_mask("car", 55, 35, 70, 50)]}
    alone = filter_frame([b], masks, cams, set())
    assert alone[0].decision == "accepted"
    votes = filter_frame([a, b], masks, cams, set())
    assert votes[0].decision == "accepted" and set(votes[0].masks) == {("CAM_FRONT", 0), ("CAM_LEFT", 0)}
    assert votes[1].decision == "zero"


def test_tracks_become_confirmed_after_their_first_keyframe(cam):
    mask = rect_mask("car", 40, 30, 60, 50)
    off = _points([(5, 5)] * 13)
    frames = [([proposal(off, track_id=3)], {"CAM_FRONT": [mask]}, {"CAM_FRONT": cam}),
              ([proposal(off, track_id=3), proposal(off, track_id=4)], {"CAM_FRONT": [mask]}, {"CAM_FRONT": cam})]
    decisions = [[v.decision for v in f] for f in filter_sequence(iter(frames))]
    assert decisions == [["zero"], ["skipped", "zero"]]
