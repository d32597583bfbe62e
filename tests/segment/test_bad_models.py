"""Corrupt, foreign and wrong ONNX files are refused with one clear BadInput, never a traceback."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from segment_helpers import IMGSZ, NAMES

from edge_omen.cli import main
from edge_omen.errors import EXIT_BAD_INPUT, EXIT_NO_INPUT, BadInput, InputMissing
from edge_omen.segment.export import export_graph
from edge_omen.segment.onnx_meta import parse_onnx, read_onnx, with_metadata
from edge_omen.segment.segmenter import OnnxSegmenter
from edge_omen.segment.yolo import read_yolo_seg


def test_header_signature_and_metadata_of_an_export(tiny):
    m = read_onnx(tiny["v8"].path)
    assert m.ir_version >= 7 and m.opsets == {"": 17} and m.producer.startswith("pytorch")
    assert [(t.name, t.elem_type, t.shape) for t in m.inputs] == [("images", "float32", ("batch", 3, *IMGSZ))]
    assert [t.name for t in m.outputs] == ["output0", "output1"]
    assert m.outputs[1].shape == ("batch", 32, IMGSZ[0] // 4, IMGSZ[1] // 4)
    assert m.metadata["names"] == "{0: 'car', 1: 'pedestrian', 2: 'truck'}"
    assert m.metadata["imgsz"] == "[96, 160]" and m.metadata["end2end"] == "False"
    assert {"Conv", "Sigmoid", "Concat"} <= m.op_types and "TopK" not in m.op_types
    assert "TopK" in read_onnx(tiny["end2end"].path).op_types
    info = read_yolo_seg(tiny["end2end"].path)
    assert (info.names, info.imgsz, info.stride, info.layout, info.batch) == (NAMES, IMGSZ, 32, "end2end", None)


def test_with_metadata_appends_and_refuses_a_key_twice(tiny):
    data = tiny["v8"].path.read_bytes()
    more = with_metadata(data, {"sim_version": "sim-1", "note": "é ünïcode"})
    assert parse_onnx(more).metadata["note"] == "é ünïcode"
    with pytest.raises(BadInput, match="already present: names"):
        with_metadata(data, {"names": "{}"})


class Two(torch.nn.Module):
    def forward(self, x):
        return x.mean((2, 3)), x[:, :, ::4, ::4]


class One(torch.nn.Module):
    def forward(self, x):
        return x.mean((2, 3))


def _write(tmp_path, name, module, outputs, metadata):
    data = export_graph(module, (1, 3, *IMGSZ), outputs)
    path = tmp_path / name
    path.write_bytes(with_metadata(data, metadata) if metadata else data)
    return path


SEG_META = {"names": str(dict(enumerate(NAMES))), "imgsz": str(list(IMGSZ)), "stride": "32", "task": "segment"}


@pytest.mark.parametrize("outputs, change, message", [
    (2, None, "has no 'names' metadata: not an Ultralytics YOLO export"),  # None: no metadata at all
    (1, {"task": "detect"}, "is a YOLO 'detect' model, not a segmentation model"),
    (1, {}, "has 1 output(s), a YOLO-seg export has 2"),
    (2, {"names": "{0: __import__('os')}"}, "metadata names = \"{0: __import__('os')}\" is not a Python literal"),
    (2, {"names": "[]"}, "is not a non-empty {id: name} dict"),
    (2, {"names": "{0: 'car', 2: 'truck'}"}, "must map ids 0..1 to non-empty strings"),
    (2, {"imgsz": "[96]"}, "metadata imgsz = '[96]' is not [h, w]"),
    (2, {"imgsz": "[64, 64]"}, "metadata imgsz [64, 64] differs from the input shape"),
    (2, {"end2end": "maybe"}, "metadata end2end = 'maybe', expected 'True' or 'False'"),
])
def test_foreign_models_are_refused_by_name(tmp_path, outputs, change, message):
    module, names = (Two(), ("output0", "output1")) if outputs == 2 else (One(), ("output0",))
    path = _write(tmp_path, "m.onnx", module, names, None if change is None else SEG_META | change)
    with pytest.raises(BadInput) as e:
        OnnxSegmenter(path, self_test=False)
    assert message in str(e.value)


def test_a_graph_whose_outputs_do_not_fit_its_names_fails_at_load(tmp_path, tiny):
    """Static shapes are not in our exports' output0, so the start-up probe catches it."""
    data = tiny["v8"].path.read_bytes()
    meta = parse_onnx(data).metadata
    # rebuild with four names instead of three: strip and re-add the metadata
    path = tmp_path / "four.onnx"
    graph = export_graph(_Export(tiny["v8"].model, "v8"), (1, 3, *IMGSZ), ("output0", "output1"))
    path.write_bytes(with_metadata(graph, meta | {"names": "{0: 'a', 1: 'b', 2: 'c', 3: 'd'}"}))
    for runtime in ("opencv", "onnxruntime"):
        with pytest.raises(BadInput, match=r"output0 has 39 rows per anchor; with 4 names and 32 mask coefficients"):
            OnnxSegmenter(path, runtime, self_test=False)


class _Export(torch.nn.Module):
    def __init__(self, model, layout):
        super().__init__()
        self.model = model
        self.layout = layout
        self.eval()  # the exporter restores the wrapper's mode onto the wrapped model afterwards

    def forward(self, x):
        self.model.export_layout = self.layout
        try:
            return self.model(x)
        finally:
            self.model.export_layout = None


def _corruptions(good: bytes):
    rng = np.random.default_rng(0)
    yield "empty", b""
    yield "text", b"this is not a model\n" * 20
    yield "jpeg", bytes.fromhex("ffd8ffe000104a464946") + rng.integers(0, 256, 400, dtype=np.uint8).tobytes()
    yield "random", rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()
    for frac in (0.001, 0.1, 0.5, 0.9, 0.999):
        yield f"truncated{frac}", good[: int(len(good) * frac)]


def test_corrupt_files_fail_clearly(tmp_path, tiny):
    good = tiny["v8"].path.read_bytes()
    for name, data in _corruptions(good):
        path = tmp_path / f"{name}.onnx"
        path.write_bytes(data)
        with pytest.raises(BadInput) as e:
            OnnxSegmenter(path, self_test=False)
        msg = str(e.value)
        assert str(path) in msg and ("not a valid ONNX model" in msg or "is empty" in msg
                                     or "has no 'names' metadata" in msg), (name, msg)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(InputMissing):
        read_onnx(tmp_path / "nope.onnx")
    with pytest.raises(BadInput, match="is a directory"):
        read_onnx(tmp_path)


def test_cli_gives_one_line_and_the_documented_code(tmp_path, tiny, capsys):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(tiny["v8"].path.read_bytes()[:5000])
    for argv, code in ((["segment", "info", str(bad)], EXIT_BAD_INPUT),
                       (["segment", "info", str(tmp_path / "none.onnx")], EXIT_NO_INPUT)):
        assert main(argv) == code
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("edge-omen: error: ") and "Traceback" not in err


def test_a_static_export_is_checked_from_the_file_alone(tmp_path, tiny):
    """Ultralytics exports have static shapes: layout and names are checked before any runtime runs."""
    meta = parse_onnx(tiny["v8"].path.read_bytes()).metadata
    graph = export_graph(_Export(tiny["v8"].model, "v8"), (1, 3, *IMGSZ), ("output0", "output1"), dynamic_batch=False)
    good = tmp_path / "static.onnx"
    good.write_bytes(with_metadata(graph, {k: v for k, v in meta.items() if k != "end2end"}))
    info = read_yolo_seg(good)
    anchors = sum((IMGSZ[0] // s) * (IMGSZ[1] // s) for s in (8, 16, 32))
    assert info.onnx.outputs[0].shape == (1, 4 + 3 + 32, anchors) and info.batch == 1
    assert (info.layout, info.layout_from) == ("v8", "output0 shape (batch, 4 + nc + 32, anchors)")
    bad = tmp_path / "static4.onnx"
    bad.write_bytes(with_metadata(graph, meta | {"names": "{0: 'a', 1: 'b', 2: 'c', 3: 'd'}"}))
    with pytest.raises(BadInput, match="output0 has 39 rows per anchor; with 4 names"):
        read_yolo_seg(bad)
