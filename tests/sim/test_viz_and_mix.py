"""Pictures draw what they are given where it is; the mix counts classes and profiles by the metrics' rule."""

from __future__ import annotations

import numpy as np
import pytest

from edge_omen.prediction import Prediction
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sequence.records import Box3D
from edge_omen.sim.mix import dataset_mix, markdown
from edge_omen.viz.bev import draw_bev
from edge_omen.viz.cameras import contact_sheet, overlay
from edge_omen.viz.colours import CLASS_COLOURS, class_colour
from edge_omen.viz.preview import render_preview


def _pixel(img, x, y, range_m=40.0):
    """The BEV pixel of ego point (x, y)."""
    size = img.shape[0]
    ppm = size / 2 / range_m
    return img[int(size / 2 - x * ppm), int(size / 2 - y * ppm)]


def test_bev_puts_boxes_and_prediction_modes_where_they_are():
    car = Box3D(1, "car", (20.0, 10.0, 0.8), (4.6, 1.9, 1.6), 0.0)
    mode = np.stack([np.linspace(-20, -20, 12), np.linspace(-9, -30, 12)], axis=1)  # (T, 2) heading right
    pred = Prediction(7, "pedestrian", 0.9, (-20.0, -8.0, 0.9), (0.7, 0.7, 1.7), 0.0, (0.0, -1.0),
                      modes=np.stack([mode, mode + 5.0]), mode_scores=np.array([0.7, 0.3]))
    img = draw_bev([car], [pred], {1: np.array([[22.0, 10.0], [30.0, 10.0]])}, range_m=40.0, size_px=400)
    assert img.shape == (400, 400, 3)
    background = _pixel(img, 33.0, -20.0)
    assert not np.array_equal(_pixel(img, 20.0, 10.0), background), "the car's footprint is drawn"
    assert np.abs(_pixel(img, -20.0, -20.0).astype(int) - CLASS_COLOURS["pedestrian"]).sum() < 60, \
        "the best mode is drawn in the class colour"
    assert np.array_equal(_pixel(img, 10.0, -30.0), background)
    with pytest.raises(ValueError):
        draw_bev(range_m=0.0)


def test_bev_draws_the_map_as_dashes_along_its_lanes_and_walkways():
    from edge_omen.sequence.map_points import lane_points, points_in_ego
    from edge_omen.sequence.records import Lane, LaneMap
    from edge_omen.viz.bev import LANE, WALKWAY

    lanes = LaneMap((Lane(1, "lane", ((-40.0, 15.0), (40.0, 15.0))), Lane(2, "crosswalk", ((25.0, -10.0), (25.0, 0.0)))))
    pts = points_in_ego(lane_points(lanes), np.eye(4), 40.0)
    img = draw_bev(range_m=40.0, size_px=400, map_points=pts)
    plain = draw_bev(range_m=40.0, size_px=400)
    drawn = lambda x, y, colour: np.abs(_pixel(img, x, y).astype(int) - colour).sum() < 40  # noqa: E731
    on_lane = [drawn(x, 15.0, LANE) for x in np.arange(-30.0, 30.0, 0.5)]
    assert 0.4 < np.mean(on_lane) < 0.9  # dashes: drawn along most of the lane, with gaps
    assert drawn(25.0, -4.0, WALKWAY) and not drawn(25.0, -4.0, LANE)
    assert not any(np.abs(_pixel(plain, x, 15.0).astype(int) - LANE).sum() < 40 for x in np.arange(-30.0, 30.0, 0.5))
    assert np.array_equal(_pixel(img, 5.0, -30.0), _pixel(plain, 5.0, -30.0))  # nothing elsewhere


def test_class_colours_are_distinct_and_unknown_classes_get_a_stable_one():
    assert len(set(CLASS_COLOURS.values())) == len(CLASS_COLOURS)
    assert class_colour("stroller") == class_colour("stroller") != class_colour("wheelchair")


def test_overlays_and_contact_sheet_and_preview_have_the_expected_layout(sim_files):
    kf = next(SequenceReader(sim_files["surround"]).keyframes())
    cam = kf.cameras["CAM_FRONT"]
    img = overlay(kf.image("CAM_FRONT"), cam, kf.gt_boxes, scale=2.0)
    assert img.shape == (2 * cam.height, 2 * cam.width, 3)
    sheet = contact_sheet(kf, kf.gt_boxes, scale=1.0)
    assert sheet.shape == (2 * (cam.height + 16), 3 * cam.width, 3)
    preview = render_preview(sim_files["surround"], 1, scale=1.0)
    assert preview.shape[0] == sheet.shape[0] + 26 and preview.shape[1] == sheet.shape[1] + sheet.shape[0]


def test_the_gallery_shows_every_class_moving_and_parked():
    from edge_omen.sim.classes import CLASSES
    from edge_omen.sim.gallery import POSES, TILE, class_gallery

    img = class_gallery(0)
    assert img.shape == (len(CLASSES) * TILE.height, len(POSES) * TILE.width, 3)


def test_mix_counts_every_box_in_range_and_classifies_parked_objects_static(sim_files):
    paths = [sim_files[n] for n in ("tiny", "night_fog_junction", "parked")]
    mix = dataset_mix(paths)
    d = mix.to_dict()
    boxes = 0
    static_parked = []
    for p in paths:
        frames = list(SequenceReader(p).keyframes(with_images=False))
        boxes += sum(1 for kf in frames for b in kf.gt_boxes if np.hypot(*b.center[:2]) < 50.0)
        for kf in frames[:-1]:
            static_parked += [b for b in kf.gt_boxes if b.velocity == (0.0, 0.0) and np.hypot(*b.center[:2]) < 50]
    assert d["boxes_within_50m"] == boxes and d["sequences"] == 3
    assert sum(v["share"] for v in d["classes"].values()) == pytest.approx(1.0, abs=1e-3)
    for n in (6, 12):
        table = d[f"profiles_{n}_steps"]
        assert sum(table["all"][p] for p in ("static", "linear", "non-linear")) == pytest.approx(1.0, abs=1e-3)
    assert static_parked and d["profiles_6_steps"]["all"]["static"] > 0
    assert "| class | static | linear | non-linear | boxes |" in markdown(mix)
