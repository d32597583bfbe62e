"""Runtime traps: end2end on OpenCV < 5 is refused with the reason; the self-test catches a runtime that
computes wrong rows; a missing onnxruntime is named."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest

from edge_omen.errors import Unavailable
from edge_omen.segment import selftest
from edge_omen.segment.runtime import GraphRunner, OnnxRuntimeBackend, OpenCVBackend, support
from edge_omen.segment.segmenter import OnnxSegmenter
from edge_omen.segment.yolo import read_yolo_seg


def test_end2end_refused_on_opencv_4(monkeypatch, tiny):
    monkeypatch.setattr(cv2, "__version__", "4.14.0")
    assert support("opencv", "v8") is None
    assert "OpenCV 4.14.0 decodes end2end YOLO graphs wrongly" in support("opencv", "end2end")
    with pytest.raises(Unavailable, match=r"cannot run .*tiny_end2end.onnx \(end2end layout\) with opencv: "
                                          r"OpenCV 4.14.0 decodes end2end"):
        OnnxSegmenter(tiny["end2end"].path, "opencv")
    OnnxSegmenter(tiny["v8"].path, "opencv")  # v8 graphs are fine there


def test_missing_onnxruntime_is_named(monkeypatch, tiny):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import raises ImportError
    assert support("onnxruntime", "v8") == "onnxruntime is not installed (pip install 'edge-omen[onnxruntime]')"
    with pytest.raises(Unavailable, match="onnxruntime is not installed"):
        GraphRunner(read_yolo_seg(tiny["v8"].path), "onnxruntime")


@pytest.mark.parametrize("runtime", ["opencv", "onnxruntime"])
def test_selftest_passes_on_both_runtimes(runtime):
    for layout in ("v8", "end2end"):
        assert selftest._check(runtime, layout, 1) is None


@pytest.mark.parametrize("backend", [OpenCVBackend, OnnxRuntimeBackend])
def test_selftest_catches_wrong_rows(monkeypatch, backend):
    """OpenCV 4.14's end2end bug, simulated: about 18 % of output0's rows come out wrong."""
    real = backend.run

    def broken(self, batch):
        out0, out1 = real(self, batch)
        out0 = out0.copy()
        if out0.shape[-1] == 38:  # end2end rows
            rows = np.arange(out0.shape[1]) % 11 < 2
            out0[:, rows, :4] = out0[:, np.roll(rows, 1), :4]
        return out0, out1

    monkeypatch.setattr(backend, "run", broken)
    selftest._check.cache_clear()
    try:
        failed = r"segmenter self-test failed on .* \(end2end layout\): (detection \d+|\d+ detections)"
        with pytest.raises(Unavailable, match=failed):
            selftest.check(backend.name, "end2end")
        assert selftest._check(backend.name, "v8", 1) is None  # the v8 graph does not go through that path
    finally:
        selftest._check.cache_clear()


def test_shipped_selftest_graphs_expect_what_a_rebuild_expects():
    """The expectations in the shipped graphs are what torch computes for them today."""
    import ast

    from edge_omen.segment.onnx_meta import parse_onnx

    for layout in ("v8", "end2end"):
        shipped = ast.literal_eval(read_yolo_seg(selftest.selftest_path(layout)).onnx.metadata[selftest.METADATA_KEY])
        graph = selftest._try_seed(layout, shipped["seed"])
        rebuilt = ast.literal_eval(parse_onnx(graph).metadata[selftest.METADATA_KEY])
        assert selftest.compare(rebuilt["detections"], shipped["detections"]) is None
        assert len(shipped["detections"]) >= 3
