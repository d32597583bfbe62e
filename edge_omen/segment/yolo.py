"""What makes an ONNX file a YOLO-seg export, and which of the two Ultralytics layouts it has.

Ultralytics writes its metadata as `str()` of Python values (`names` = "{0: 'car', 1: 'pedestrian'}",
`imgsz` = "[256, 704]", `end2end` = "True"); they are parsed with `int()` and `ast.literal_eval`,
never `eval`. The layout comes from metadata `end2end`, else metadata `args` with `'nms': True`, else
the shape of output0 (last dimension 6 + 32 -> end2end). Every way a file can fail to be a usable
YOLO-seg export is a BadInput naming the file and what is wrong.
"""

from __future__ import annotations

import ast
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ..errors import BadInput
from .onnx_meta import OnnxModel, TensorInfo, read_onnx

Layout = Literal["v8", "end2end"]
LAYOUTS: tuple[Layout, ...] = ("v8", "end2end")
NUM_MASKS = 32  # Ultralytics' nm: mask coefficients per detection = prototype channels


@dataclass(frozen=True)
class YoloSegInfo:
    """A YOLO-seg ONNX export, described from its file alone."""

    path: Path
    names: tuple[str, ...]  # class id -> name
    imgsz: tuple[int, int]  # (h, w) of the letterboxed input
    stride: int
    layout: Layout
    layout_from: str  # which rule decided the layout
    batch: int | None  # fixed batch size of the graph, None when dynamic
    input_name: str
    onnx: OnnxModel
    nm: int = NUM_MASKS

    @property
    def nc(self) -> int:
        return len(self.names)

    def summary(self) -> dict[str, Any]:
        return {
            "path": str(self.path), "names": list(self.names), "nc": self.nc, "imgsz": list(self.imgsz),
            "stride": self.stride, "layout": self.layout, "layout_from": self.layout_from,
            "batch": self.batch if self.batch is not None else "dynamic", "mask_coefficients": self.nm,
            "inputs": [_tensor(t) for t in self.onnx.inputs], "outputs": [_tensor(t) for t in self.onnx.outputs],
            "producer": self.onnx.producer, "opset": self.onnx.opsets.get("", None),
            "description": self.onnx.metadata.get("description", ""), "author": self.onnx.metadata.get("author", ""),
            "license": self.onnx.metadata.get("license", ""),
        }


def read_yolo_seg(path: str | os.PathLike[str]) -> YoloSegInfo:
    path = Path(path)
    return yolo_seg_info(read_onnx(path), path)


def yolo_seg_info(model: OnnxModel, path: Path) -> YoloSegInfo:
    meta = model.metadata
    where = str(path)
    if "names" not in meta:
        raise BadInput(f"{where} has no 'names' metadata: not an Ultralytics YOLO export",
                       "export with Ultralytics (model.export(format='onnx')), which writes the class names")
    task = meta.get("task", "segment")
    if task != "segment":
        raise BadInput(f"{where} is a YOLO '{task}' model, not a segmentation model (task 'segment')",
                       "export a -seg model (e.g. yoloe-26l-seg.pt)")
    names = _names(meta["names"], where)
    if len(model.inputs) != 1:
        raise BadInput(f"{where} has {len(model.inputs)} inputs, a YOLO-seg export has 1 (images)")
    inp = model.inputs[0]
    if inp.shape is not None and (len(inp.shape) != 4 or inp.shape[1] not in (3, "?")):
        raise BadInput(f"{where}: input {inp.name} has shape {list(inp.shape)}, expected (batch, 3, h, w)")
    if inp.elem_type != "float32":
        raise BadInput(f"{where}: input {inp.name} is {inp.elem_type}; this runtime feeds float32",
                       "export without half=True / int8")
    if len(model.outputs) != 2:
        raise BadInput(f"{where} has {len(model.outputs)} output(s), a YOLO-seg export has 2 "
                       "(output0 detections, output1 mask prototypes)",
                       "is it a detection-only model? export a -seg model")
    imgsz = _imgsz(meta, inp, where)
    stride = _int(meta.get("stride", "32"), "stride", where)
    if imgsz[0] % stride or imgsz[1] % stride:
        raise BadInput(f"{where}: imgsz {list(imgsz)} is not a multiple of stride {stride}")
    out0, out1 = model.outputs
    if out1.shape is not None:
        if len(out1.shape) != 4:
            raise BadInput(f"{where}: output1 has shape {list(out1.shape)}, "
                           "expected mask prototypes (batch, 32, h/4, w/4)")
        nm = out1.shape[1]
    else:
        nm = NUM_MASKS
    nm = nm if isinstance(nm, int) else NUM_MASKS
    layout, layout_from = _layout(meta, out0, nm, where)
    check_output0(out0.shape, layout, len(names), nm, where)
    batch = inp.shape[0] if inp.shape is not None and isinstance(inp.shape[0], int) else None
    return YoloSegInfo(path, names, imgsz, stride, layout, layout_from, batch, inp.name, model, nm)


def check_output0(shape: tuple[int | str, ...] | None, layout: Layout, nc: int, nm: int, where: str) -> None:
    """Refuse an output0 whose (known) dimensions do not fit the layout and class count."""
    if shape is None:
        return
    if len(shape) != 3:
        raise BadInput(f"{where}: output0 has shape {list(shape)}, expected 3 dimensions")
    if layout == "v8":
        if isinstance(shape[1], int) and shape[1] != 4 + nc + nm:
            raise BadInput(f"{where}: output0 has {shape[1]} rows per anchor; with {nc} names and {nm} mask "
                           f"coefficients a v8-layout export has 4 + {nc} + {nm} = {4 + nc + nm}",
                           "do 'names' match the model? is it a -seg export?")
    elif isinstance(shape[2], int) and shape[2] != 6 + nm:
        raise BadInput(f"{where}: output0 rows have {shape[2]} values; "
                       f"an end2end-layout export has 6 + {nm} = {6 + nm}")


def _layout(meta: dict[str, str], out0: TensorInfo, nm: int, where: str) -> tuple[Layout, str]:
    if "end2end" in meta:
        value = meta["end2end"].strip()
        if value not in ("True", "False"):
            raise BadInput(f"{where}: metadata end2end = {value!r}, expected 'True' or 'False'")
        if value == "True":
            return "end2end", "metadata end2end=True"
        if not _args(meta, where).get("nms"):
            return "v8", "metadata end2end=False"
    if _args(meta, where).get("nms"):
        return "end2end", "metadata args nms=True (NMS inside the graph)"
    shape = out0.shape
    if shape is not None and len(shape) == 3 and shape[2] == 6 + nm:
        return "end2end", f"output0 rows of 6 + {nm} values"
    if shape is not None and len(shape) == 3 and isinstance(shape[1], int):
        return "v8", "output0 shape (batch, 4 + nc + 32, anchors)"
    raise BadInput(f"{where}: cannot tell the output layout: no end2end metadata and output0 has shape "
                   f"{list(shape) if shape else 'unknown'}")


def _literal(text: str, key: str, where: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        raise BadInput(f"{where}: metadata {key} = {text[:80]!r} is not a Python literal") from None


def _names(text: str, where: str) -> tuple[str, ...]:
    value = _literal(text, "names", where)
    if isinstance(value, list):
        value = dict(enumerate(value))
    if not isinstance(value, dict) or not value:
        raise BadInput(f"{where}: metadata names = {text[:80]!r} is not a non-empty {{id: name}} dict")
    if sorted(value) != list(range(len(value))) or not all(isinstance(v, str) and v for v in value.values()):
        raise BadInput(f"{where}: metadata names must map ids 0..{len(value) - 1} to non-empty strings, "
                       f"got {text[:80]!r}")
    names = tuple(value[i] for i in range(len(value)))
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise BadInput(f"{where}: metadata names repeat {', '.join(dupes)}")
    return names


def _imgsz(meta: dict[str, str], inp: TensorInfo, where: str) -> tuple[int, int]:
    if "imgsz" in meta:
        value = _literal(meta["imgsz"], "imgsz", where)
        if isinstance(value, int):
            value = [value, value]
        if not (isinstance(value, (list, tuple)) and len(value) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) and 32 <= v <= 8192 for v in value)):
            raise BadInput(f"{where}: metadata imgsz = {meta['imgsz'][:40]!r} is not [h, w]")
        h, w = value
        if inp.shape is not None and all(isinstance(d, int) for d in inp.shape[2:]) and tuple(inp.shape[2:]) != (h, w):
            raise BadInput(f"{where}: metadata imgsz {[h, w]} differs from the input shape {list(inp.shape)}")
        return h, w
    if inp.shape is not None and all(isinstance(d, int) for d in inp.shape[2:]):
        return int(inp.shape[2]), int(inp.shape[3])
    raise BadInput(f"{where}: no imgsz metadata and the input size is dynamic", "export with a fixed imgsz")


def _int(text: str, key: str, where: str) -> int:
    try:
        value = int(text.strip())
    except ValueError:
        value = _literal(text, key, where)
        if isinstance(value, (list, tuple)) and value:
            value = max(value)
    if not isinstance(value, int) or value < 1:
        raise BadInput(f"{where}: metadata {key} = {text[:40]!r} is not a positive integer")
    return value


def _args(meta: dict[str, str], where: str) -> dict[str, Any]:
    if "args" not in meta:
        return {}
    value = _literal(meta["args"], "args", where)
    return value if isinstance(value, dict) else {}


def _tensor(t: TensorInfo) -> dict[str, Any]:
    return {"name": t.name, "type": t.elem_type, "shape": list(t.shape) if t.shape is not None else None}
