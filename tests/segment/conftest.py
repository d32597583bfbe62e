"""Tiny YOLO-seg models of both layouts, built and exported at test time (about a second each)."""

from __future__ import annotations

import pytest

from edge_omen.segment.export import export_onnx
from edge_omen.segment.selftest import selftest_model
from segment_helpers import IMGSZ, NAMES, Tiny


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> dict[str, Tiny]:
    out = {}
    for layout in ("v8", "end2end"):
        model = selftest_model(7, IMGSZ, NAMES, max_det=60)
        path = tmp_path_factory.mktemp("models") / f"tiny_{layout}.onnx"
        path.write_bytes(export_onnx(model, layout))
        out[layout] = Tiny(layout, path, model)
    return out
