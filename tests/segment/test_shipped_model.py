"""The shipped simulated-world segmenter: made for the current world, small, loads through the vehicle code."""

from __future__ import annotations

import json

import numpy as np
import pytest

from edge_omen.config import SegmentConfig
from edge_omen.segment.segmenter import OnnxSegmenter
from edge_omen.segment.yolo import read_yolo_seg
from edge_omen.sim import SAME_IMAGES, SIM_VERSION
from edge_omen.sim.classes import CLASS_NAMES

MODEL = SegmentConfig().model
PROVENANCE = MODEL.with_suffix(".json")


def test_it_was_trained_on_a_world_whose_images_are_todays():
    """A world change that moves agents differently keeps the segmenter (SAME_IMAGES); one that draws
    images differently retrains it."""
    meta = read_yolo_seg(MODEL).onnx.metadata
    assert SIM_VERSION in SAME_IMAGES
    assert meta["sim_version"] in SAME_IMAGES, (
        f"the shipped segmenter was trained on sim {meta['sim_version']}, whose images are not those of sim "
        f"{SIM_VERSION}: regenerate the data and retrain with the command in {PROVENANCE.name}")
    assert json.loads(PROVENANCE.read_text())["sim_version"] == meta["sim_version"]


def test_it_looks_like_an_ultralytics_export():
    info = read_yolo_seg(MODEL)
    assert info.names == CLASS_NAMES and info.onnx.metadata["task"] == "segment"
    assert info.layout in ("v8", "end2end") and info.imgsz == (160, 448) and info.stride == 32
    assert [o.name for o in info.onnx.outputs] == ["output0", "output1"] and info.onnx.inputs[0].name == "images"
    assert MODEL.stat().st_size < 5_000_000
    assert json.loads(PROVENANCE.read_text())["command"].startswith("edge-omen segment train")


@pytest.fixture(scope="module")
def keyframe(tmp_path_factory):
    from edge_omen.sequence.reader import SequenceReader
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset

    out = tmp_path_factory.mktemp("sim")
    (summary,) = generate_dataset(DatasetSpec(out, 1, 424242, preset("surround"), keyframes=1))
    return next(SequenceReader(summary.path).keyframes())


def test_it_segments_simulated_objects_on_both_runtimes(keyframe):
    images = {cam: keyframe.image(cam) for cam in keyframe.images}
    label = {b.track_id: b.label for b in keyframe.gt_boxes}
    results = {rt: OnnxSegmenter(MODEL, rt).segment(images) for rt in ("opencv", "onnxruntime")}
    a, b = results["opencv"], results["onnxruntime"]
    assert [(i.label, i.area) for c in a for i in a[c]] == [(i.label, i.area) for c in b for i in b[c]]
    hits = 0
    for cam, insts in a.items():
        ids = keyframe.mask(cam)
        for inst in insts:
            gt = [i for i in np.unique(ids[inst.mask]) if i and label.get(int(i)) == inst.label]
            for i in gt:
                g = ids == i
                hits += (g & inst.mask).sum() / (g | inst.mask).sum() >= 0.5
    assert hits >= 3  # it finds real objects of the right class (quality: docs/segmenter.md)
