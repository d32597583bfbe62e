"""Decoded boxes and masks equal a torch reference computed from the same raw outputs, on every installed runtime."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import yolo_reference as ref
from segment_helpers import IMGSZ, NAMES, installed_runtimes

from edge_omen.segment import decode
from edge_omen.segment.letterbox import Letterbox, to_input
from edge_omen.segment.segmenter import OnnxSegmenter
from edge_omen.segment.selftest import selftest_image, selftest_path

CONF, IOU = 0.25, 0.5
# (h, w) of camera images: padding left/right, no padding, padding top/bottom, upscaling, a thin strip
SIZES = [(90, 100), (96, 160), (120, 64), (200, 333), (37, 251)]


def camera_images() -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    out = []
    for h, w in SIZES:
        img = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
        cv2.rectangle(img, (w // 5, h // 4), (w // 2, 3 * h // 4), (30, 200, 60), -1)
        out.append(img)
    return out


def _compare(insts, refs):
    assert [i.label for i in insts] == [NAMES[d.cls] for d in refs]
    for inst, d in zip(insts, refs):
        assert inst.score == pytest.approx(d.score, abs=1e-6)
        assert np.allclose(inst.box, d.box_source.numpy(), atol=1e-3)
        want = d.mask.numpy()
        assert inst.mask.shape == want.shape
        # float32 against float64: only pixels whose logit rounds across 0 may differ
        assert (inst.mask != want).sum() <= max(2, 0.001 * want.sum())


@pytest.mark.parametrize("layout", ["v8", "end2end"])
def test_runtime_outputs_equal_torch(tiny, layout):
    batch, _ = to_input(camera_images(), IMGSZ)
    model = tiny[layout].model
    model.export_layout = layout
    with torch.no_grad():
        want0, want1 = (t.numpy() for t in model(torch.from_numpy(batch)))
    model.export_layout = None
    for runtime in installed_runtimes(layout):
        seg = OnnxSegmenter(tiny[layout].path, runtime, self_test=False)
        got0, got1, _ = seg.raw(camera_images())
        assert got0.shape == want0.shape and got1.shape == want1.shape
        assert np.abs(got1 - want1).max() < 1e-4
        if layout == "v8":
            assert np.abs(got0 - want0).max() < 1e-3
        else:  # the rows that pass the score filter, in order (no near-ties among them)
            for g, w in zip(got0, want0):
                keep = w[:, 4] > CONF
                assert np.abs(g[keep] - w[keep]).max() < 1e-3


@pytest.mark.parametrize("layout", ["v8", "end2end"])
def test_decode_matches_the_torch_reference(tiny, layout):
    images = camera_images()
    for runtime in installed_runtimes(layout):
        seg = OnnxSegmenter(tiny[layout].path, runtime, CONF, IOU, self_test=False)
        out0, out1, boxes = seg.raw(images)
        total = 0
        for i, img in enumerate(images):
            det = decode.select(layout, out0[i], len(NAMES), CONF, IOU)
            insts = decode.instances(det, out1[i], boxes[i], NAMES)
            rows = (ref.select_v8(out0[i], len(NAMES), CONF, IOU) if layout == "v8"
                    else ref.select_end2end(out0[i], len(NAMES), CONF))
            refs = ref.masks(rows, out1[i], IMGSZ, img.shape[:2])
            _compare(insts, refs)
            total += len(insts)
            # the same result through the public interface
            again = seg.segment({"cam": img})["cam"]
            assert [(a.label, a.score, a.area) for a in again] == [(b.label, b.score, b.area) for b in insts]
        assert total >= 3 * len(images)  # not a vacuous comparison
        assert len({i.label for i in insts}) >= 2 or layout == "end2end"


@pytest.mark.parametrize("layout", ["v8", "end2end"])
def test_class_filter_matches_the_reference(tiny, layout):
    images = camera_images()[:2]
    seg = OnnxSegmenter(tiny[layout].path, "onnxruntime" if "onnxruntime" in installed_runtimes(layout) else "opencv",
                        CONF, IOU, self_test=False)
    out0, out1, boxes = seg.raw(images)
    keep = np.array([n == "pedestrian" for n in NAMES])
    for i, img in enumerate(images):
        insts = decode.instances(decode.select(layout, out0[i], 3, CONF, IOU, keep), out1[i], boxes[i], NAMES)
        rows = (ref.select_v8(out0[i], 3, CONF, IOU, {1}) if layout == "v8"
                else ref.select_end2end(out0[i], 3, CONF, {1}))
        _compare(insts, ref.masks(rows, out1[i], IMGSZ, img.shape[:2]))
        assert {x.label for x in insts} <= {"pedestrian"}


def test_end2end_duplicate_anchor_rows_are_dropped():
    # the built-in self-test graph was chosen so that an anchor passes the filter with two classes
    seg = OnnxSegmenter(selftest_path("end2end"), installed_runtimes("end2end")[0], CONF, IOU, self_test=False)
    out0, _, _ = seg.raw([selftest_image()])
    rows = out0[0][out0[0][:, 4] > CONF]
    assert len(np.unique(rows[:, :4], axis=0)) < len(rows)
    det = decode.select_end2end(out0[0], 3, CONF)
    assert len(np.unique(det.boxes, axis=0)) == len(det) == len(np.unique(rows[:, :4], axis=0))


# --- hand-made outputs: the geometry and the rules, without a network -------------------------------------


def test_box_and_mask_map_back_through_the_letterbox():
    lb = Letterbox.fit((100, 200), (96, 160))  # r = 0.8, 160 x 80 image, 8 rows of padding above and below
    assert (lb.r, lb.new_hw, lb.top, lb.left) == (0.8, (80, 160), 8, 0)
    nm, mh, mw = 32, 24, 40
    protos = np.zeros((nm, mh, mw), np.float32)
    protos[0] = 1.0  # logit +1 everywhere: the mask is the box
    det = decode.Detections(np.array([[40, 28, 120, 68]], np.float32), np.array([0.9], np.float32),
                            np.array([1]), np.eye(1, nm, dtype=np.float32))
    (inst,) = decode.instances(det, protos, lb, NAMES)
    assert inst.label == "pedestrian" and inst.box == (50.0, 25.0, 150.0, 75.0)
    # Worked by hand: kept prototype columns 10..29 and rows 7..16; the 4x bilinear upsample of that
    # crop is positive on input columns 38..121 and rows 26..69 (the mask bleeds 2 px past the box, as
    # Ultralytics' does); without the 8 padding rows and resized by 1/0.8, value > 0.5 on camera
    # columns 48..151 and rows 23..76.
    want = np.zeros((100, 200), bool)
    want[23:77, 48:152] = True
    assert np.array_equal(inst.mask, want)
    assert inst.origin == (48, 23) and inst.area == 54 * 104


def _v8_output(boxes_xywh, cls_scores, nm=32):
    n = len(boxes_xywh)
    out = np.zeros((4 + cls_scores.shape[1] + nm, n), np.float32)
    out[:4] = np.asarray(boxes_xywh, np.float32).T
    out[4:4 + cls_scores.shape[1]] = cls_scores.T
    return out


def test_v8_nms_is_class_aware_and_greedy():
    boxes = [[50, 50, 20, 20], [51, 50, 20, 20], [52, 50, 20, 20], [120, 50, 20, 20], [60, 50, 20, 20]]
    scores = np.array([[0.9, 0, 0], [0.8, 0, 0], [0, 0.7, 0], [0.6, 0, 0], [0.2, 0, 0]], np.float32)
    det = decode.select_v8(_v8_output(boxes, scores), 3, conf=0.25, iou=0.7)
    # 1 overlaps 0 (IoU 0.9) in the same class: gone; 2 overlaps too but is another class: kept;
    # 4 is under the score threshold
    assert det.scores.tolist() == pytest.approx([0.9, 0.7, 0.6])
    assert det.classes.tolist() == [0, 1, 0]
    assert det.boxes[0].tolist() == [40, 40, 60, 60]
    keep = np.array([True, False, False])
    assert decode.select_v8(_v8_output(boxes, scores), 3, 0.25, 0.7, keep).classes.tolist() == [0, 0]
    # the best class decides before the request filters: the pedestrian box is not reported as a car
    both = np.array([[0.3, 0.9, 0]], np.float32)
    assert len(decode.select_v8(_v8_output([[50, 50, 20, 20]], both), 3, 0.25, 0.7, keep)) == 0


def test_end2end_filter_rules():
    nm = 32
    rows = np.zeros((6, 6 + nm), np.float32)
    rows[0, :6] = [10, 10, 30, 30, 0.9, 2]
    rows[1, :6] = [10, 10, 30, 30, 0.5, 0]  # the same anchor as row 0, another class: dropped
    rows[2, :6] = [40, 10, 60, 30, 0.6, 1]
    rows[3, :6] = [40, 40, 60, 60, 0.2, 1]  # under the threshold
    rows[4, :6] = [70, 40, 90, 60, 0.8, 7]  # class id outside the vocabulary
    rows[5, :6] = [70, 40, np.nan, 60, 0.95, 1]  # not finite
    det = decode.select_end2end(rows, 3, conf=0.25)
    assert det.scores.tolist() == pytest.approx([0.9, 0.6]) and det.classes.tolist() == [2, 1]
    # asking for class 0 does not resurrect row 1: that anchor is a class-2 object
    assert len(decode.select_end2end(rows, 3, 0.25, np.array([True, False, False]))) == 0
