"""Export a SegNet to ONNX bytes that look like an Ultralytics YOLO-seg export.

Same signature (`images` -> `output0`, `output1`), the same legacy TorchScript exporter Ultralytics
uses (`dynamo=False`: torch 2.13's default dynamo exporter writes graphs OpenCV cannot load), and the
same metadata keys, each value `str()` of a Python object (Ultralytics' exporter does exactly that),
so `names`, `imgsz`, `args` ... read back with `ast.literal_eval`. The batch axis is dynamic, so one
run can hold every camera of a keyframe.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import warnings
from collections.abc import Iterator
from datetime import datetime, timezone

import torch

from .. import __version__
from ..errors import Unavailable
from .net import Layout, SegNet
from .onnx_meta import parse_onnx, with_metadata

OPSET = 17


def export_onnx(model: SegNet, layout: Layout, extra_metadata: dict[str, str] | None = None,
                description: str = "edge-omen simulated-world segmenter") -> bytes:
    """The ONNX file for `model` in `layout`, as bytes (write them with durable.atomic_write)."""
    cfg = model.cfg
    h, w = cfg.imgsz
    was_training = model.training
    model.eval()
    model.export_layout = layout
    try:
        graph = export_graph(model, (1, 3, h, w), ("output0", "output1"))
    finally:
        model.export_layout = None
        model.train(was_training)
    metadata = {
        "description": description,
        "author": "edge-omen",
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "version": f"edge-omen {__version__}",
        "license": "Apache-2.0 (edge-omen's own weights, trained on its simulated world)",
        "docs": "docs/segmenter.md",
        "stride": "32",
        "task": "segment",
        "batch": "1",
        "imgsz": str([h, w]),
        "names": str(dict(enumerate(cfg.names))),
        "args": str({"batch": 1, "half": False, "dynamic": True, "simplify": False, "opset": OPSET,
                     "nms": False}),
        "channels": "3",
        "end2end": str(layout == "end2end"),
    }
    metadata.update(extra_metadata or {})
    return with_metadata(graph, metadata)


def export_graph(module: torch.nn.Module, input_shape: tuple[int, ...], output_names: tuple[str, ...],
                 dynamic_batch: bool = True) -> bytes:
    """Any module -> ONNX bytes with input `images` (no metadata), the way Ultralytics exports."""
    buf = io.BytesIO()
    axes = {name: {0: "batch"} for name in ("images", *output_names)} if dynamic_batch else None
    with warnings.catch_warnings(), torch.no_grad(), _without_onnx_package():
        warnings.simplefilter("ignore")  # TracerWarnings about shape-dependent Python values
        torch.onnx.export(module, (torch.zeros(*input_shape),), buf, dynamo=False, opset_version=OPSET,
                          input_names=["images"], output_names=list(output_names), dynamic_axes=axes)
    graph = buf.getvalue()
    if set(parse_onnx(graph).opsets) != {""}:  # only standard ops: nothing was left for `onnx` to splice in
        raise AssertionError(f"unexpected operator domains in the export: {parse_onnx(graph).opsets}")
    return graph


@contextlib.contextmanager
def _without_onnx_package() -> Iterator[None]:
    """Let torch's TorchScript exporter run without the `onnx` package.

    The exporter imports `onnx` for one step only: splicing custom onnx-script functions into the
    finished graph. SegNet uses none (export_onnx checks that every operator is a standard one), so
    that step returns the bytes unchanged, and the package (17 MB, not a dependency) is not needed.
    """
    if importlib.util.find_spec("onnx") is not None:
        yield
        return
    from torch.onnx._internal.torchscript_exporter import onnx_proto_utils as utils

    original = getattr(utils, "_add_onnxscript_fn", None)
    if original is None:
        raise Unavailable("this torch's ONNX exporter needs the `onnx` package", "pip install onnx")
    utils._add_onnxscript_fn = lambda model_bytes, custom_opsets: model_bytes
    try:
        yield
    finally:
        utils._add_onnxscript_fn = original
