"""The Segmenter interface: per-camera instances at each camera's resolution, the prompt, unknown classes."""

from __future__ import annotations

import numpy as np
import pytest
from segment_helpers import NAMES, installed_runtimes
from test_decode import camera_images

from edge_omen.errors import BadInput
from edge_omen.segment.export import export_graph
from edge_omen.segment.instance import Instance
from edge_omen.segment.onnx_meta import parse_onnx, with_metadata
from edge_omen.segment.segmenter import OnnxSegmenter, UnknownClasses
from test_bad_models import _Export


@pytest.fixture(scope="module")
def seg(tiny):
    return OnnxSegmenter(tiny["v8"].path, installed_runtimes("v8")[0])


def test_instances_per_camera_at_camera_resolution(seg):
    imgs = dict(zip(("CAM_FRONT", "CAM_BACK", "CAM_LEFT"), camera_images()[2:5]))
    result = seg.segment(imgs, ["car", "pedestrian", "truck"])
    assert list(result) == list(imgs) and result.unknown == () and result.vocabulary == NAMES
    n = 0
    for cam, insts in result.items():
        assert [i.score for i in insts] == sorted((i.score for i in insts), reverse=True)
        for inst in insts:
            assert inst.mask.shape == imgs[cam].shape[:2] and inst.mask.dtype == bool and inst.area > 0
            x1, y1, x2, y2 = inst.box
            assert 0 <= x1 <= x2 <= imgs[cam].shape[1] and 0 <= y1 <= y2 <= imgs[cam].shape[0]
            n += 1
    assert n > 5
    counts = result.counts()
    assert sum(sum(c.values()) for c in counts.values()) == n


def test_unknown_classes_are_reported_with_the_vocabulary(seg):
    imgs = {"CAM_FRONT": camera_images()[0]}
    result = seg.segment(imgs, ["bicycle", "car", "Car"])
    assert result.unknown == ("bicycle", "Car") and result.vocabulary == NAMES
    assert {i.label for i in result["CAM_FRONT"]} <= {"car"}
    assert result.counts() == {"CAM_FRONT": {"car": len(result["CAM_FRONT"])}}
    with pytest.raises(UnknownClasses) as e:
        result.require_known()
    assert str(e.value).startswith("the segmenter does not know class(es) bicycle, Car; its vocabulary: car, "
                                   "pedestrian, truck")
    nothing = seg.segment(imgs, ["bicycle"])
    assert nothing["CAM_FRONT"] == [] and nothing.unknown == ("bicycle",)


def test_prompt_selects_and_none_means_all(seg):
    imgs = {"a": camera_images()[1]}
    everything = seg.segment(imgs)
    assert everything.requested == NAMES
    labels = {i.label for i in everything["a"]}
    assert len(labels) >= 2
    only = seg.segment(imgs, [sorted(labels)[0]])
    assert {i.label for i in only["a"]} == {sorted(labels)[0]}
    assert seg.segment({}, ["car"]).instances == {}


def test_bad_images_are_refused(seg):
    for img in (np.zeros((10, 10), np.uint8), np.zeros((10, 10, 3), np.float32), np.zeros((10, 10, 4), np.uint8),
                "not an image"):
        with pytest.raises(BadInput, match="expected an \\(h, w, 3\\) uint8 BGR array"):
            seg.segment({"cam": img}, ["car"])


def test_a_fixed_batch_graph_is_fed_in_chunks(tmp_path, tiny, seg):
    graph = export_graph(_Export(tiny["v8"].model, "v8"), (2, 3, 96, 160), ("output0", "output1"), dynamic_batch=False)
    path = tmp_path / "batch2.onnx"
    path.write_bytes(with_metadata(graph, parse_onnx(tiny["v8"].path.read_bytes()).metadata | {}))
    fixed = OnnxSegmenter(path, installed_runtimes("v8")[0])
    assert fixed.info.batch == 2
    imgs = dict(zip("abc", camera_images()[:3]))  # 3 cameras: one full chunk and one padded
    a, b = fixed.segment(imgs), seg.segment(imgs)
    for cam in imgs:
        assert [(i.label, round(i.score, 5), i.area) for i in a[cam]] == [(i.label, round(i.score, 5), i.area)
                                                                          for i in b[cam]]


def test_instance_contains_and_mask():
    roi = np.zeros((3, 4), bool)
    roi[1, 2] = roi[2, 3] = True
    inst = Instance("car", 0.9, (10.0, 20.0, 14.0, 23.0), (30, 40), (10, 20), roi)
    assert inst.area == 2 and inst.mask.sum() == 2 and inst.mask[21, 12] and inst.mask[22, 13]
    uv = np.array([[12.5, 21.9], [13.0, 22.0], [12.0, 22.0], [-1, 5], [1e9, 3], [np.nan, 21], [12.5, np.inf]])
    assert inst.contains(uv).tolist() == [True, True, False, False, False, False, False]
    assert inst.to_dict() == {"class": "car", "score": 0.9, "box": [10.0, 20.0, 14.0, 23.0], "area": 2}
