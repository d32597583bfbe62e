"""Geometry checked from what is written: calibration, extrinsics, poses, boxes and masks read back."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge_omen.sequence.reader import SequenceReader

NAMES = ("tiny", "night_fog_junction", "surround")


def _centre_pixels(kf, box):
    """(camera, u, v) for every camera the box centre projects into."""
    out = []
    for name, cam in kf.cameras.items():
        uv, depth = cam.project(np.array([box.center]))
        u, v = uv[0]
        if depth[0] > 0.2 and 0 <= u < cam.width and 0 <= v < cam.height:
            out.append((name, int(u), int(v)))
    return out


def _near(mask, u, v, tid):
    return bool((mask[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2] == tid).any())


@pytest.mark.parametrize("name", NAMES)
def test_visible_box_centres_land_on_their_own_mask_and_hidden_ones_are_marked(sim_files, name):
    checked = hidden = 0
    for kf in SequenceReader(sim_files[name]).keyframes():
        masks = {c: kf.mask(c) for c in kf.cameras}
        for box in kf.gt_boxes:
            hits = _centre_pixels(kf, box)
            if not hits:
                continue
            on_own = any(_near(masks[c], u, v, box.track_id) for c, u, v in hits)
            if box.visibility >= 0.999:
                assert on_own, f"{name} kf {kf.index}: fully visible track {box.track_id} ({box.label}) " \
                               f"centre is not on its own mask"
                checked += 1
            if not on_own:
                hidden += 1
                assert box.visibility < 1.0, f"track {box.track_id}'s centre is hidden but it is marked fully visible"
    assert checked > 5


@pytest.mark.parametrize("name", NAMES)
def test_every_mask_pixel_lies_inside_its_projected_3d_box(sim_files, name):
    regions = 0
    for kf in SequenceReader(sim_files[name]).keyframes():
        boxes = {b.track_id: b for b in kf.gt_boxes}
        for cname, cam in kf.cameras.items():
            mask = kf.mask(cname)
            ids = set(np.unique(mask).tolist()) - {0}
            assert ids <= set(boxes), f"mask of {cname} names tracks without ground truth: {ids - set(boxes)}"
            for tid in ids:
                uv, depth = cam.project(boxes[tid].corners())
                if (depth < 0.2).any():
                    continue  # straddles the camera plane: its hull is not the projection
                hull = np.zeros_like(mask, np.uint8)  # pixel centres at integer coordinates, as OpenCV draws
                cv2.fillConvexPoly(hull, cv2.convexHull(np.round(uv * 16).astype(np.int32)), 1, cv2.LINE_8, 4)
                hull = cv2.dilate(hull, np.ones((3, 3), np.uint8))
                outside = np.count_nonzero((mask == tid) & (hull == 0))
                assert outside == 0, f"{name} kf {kf.index} {cname}: {outside} pixels of track {tid} outside its box"
                regions += 1
    assert regions > 10


@pytest.mark.parametrize("name", NAMES)
def test_visibility_agrees_with_the_masks(sim_files, name):
    for kf in SequenceReader(sim_files[name]).keyframes():
        masks = [kf.mask(c) for c in kf.cameras]
        for box in kf.gt_boxes:
            pixels = sum(int(np.count_nonzero(m == box.track_id)) for m in masks)
            assert 0.0 <= box.visibility <= 1.0
            if box.visibility == 0.0:
                assert pixels == 0, f"track {box.track_id} has visibility 0 but {pixels} mask pixels"
            else:
                assert pixels > 0


def test_cameras_look_where_the_rig_says(sim_files):
    """Boxes seen in CAM_FRONT are ahead of the ego, in CAM_BACK behind it (extrinsics as written)."""
    seen = {"CAM_FRONT": [], "CAM_BACK": []}
    for kf in SequenceReader(sim_files["surround"]).keyframes():
        boxes = {b.track_id: b for b in kf.gt_boxes}
        for cname in seen:
            for tid in set(np.unique(kf.mask(cname)).tolist()) - {0}:
                seen[cname].append(boxes[tid].center[0])
    assert seen["CAM_FRONT"] and seen["CAM_BACK"]
    assert min(seen["CAM_FRONT"]) > 0 and max(seen["CAM_BACK"]) < 1.0


def test_boxes_move_consistently_with_their_velocity_and_the_ego_poses(sim_files):
    """Centre displacement in the map frame over 0.5 s matches the written velocity (moving objects)."""
    frames = [(kf.ego_pose.matrix(), {b.track_id: b for b in kf.gt_boxes})
              for kf in SequenceReader(sim_files["surround"]).keyframes(with_images=False)]
    compared = 0
    for (p0, b0), (p1, b1) in zip(frames, frames[1:]):
        for tid in set(b0) & set(b1):
            c0 = p0 @ np.array([*b0[tid].center, 1.0])
            c1 = p1 @ np.array([*b1[tid].center, 1.0])
            v0 = p0[:2, :2] @ np.array(b0[tid].velocity)
            v1 = p1[:2, :2] @ np.array(b1[tid].velocity)
            predicted = (v0 + v1) / 2 * 0.5
            assert np.linalg.norm((c1 - c0)[:2] - predicted) < 0.5 + 0.2 * np.linalg.norm(predicted)
            compared += 1
    assert compared > 20
