"""Run a YOLO-seg ONNX graph: OpenCV DNN (the default, a project dependency) or onnxruntime (faster).

Both take the letterboxed batch (B, 3, H, W) and return (output0, output1) for it. A graph with a
fixed batch size is fed in chunks of that size (the last one padded); a dynamic one takes every
camera of a keyframe in one run. Loading probes the graph once with a blank batch, so a model that
loads but cannot run, or whose outputs do not fit its metadata, fails at start-up with its reason,
not mid-drive.

Known trap (spec/segmenter.md): OpenCV 4.14 computes wrong boxes and coefficients for about 18 % of
the rows of end2end graphs (an integer division done in float) and OpenCV 4.10 cannot parse TopK;
end2end graphs are refused on OpenCV < 5, and selftest.py checks the decode of a built-in end2end
graph on whichever runtime is chosen.
"""

from __future__ import annotations

import importlib
import os
from typing import Literal, Protocol

import numpy as np

from ..errors import BadInput, Unavailable
from .yolo import Layout, YoloSegInfo, check_output0

Runtime = Literal["opencv", "onnxruntime"]
RUNTIMES: tuple[Runtime, ...] = ("opencv", "onnxruntime")
OPENCV_MIN_END2END = 5  # major version from which OpenCV DNN runs end2end graphs correctly
OUTPUT_NAMES = ("output0", "output1")


class Backend(Protocol):
    name: Runtime

    def run(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def support(runtime: Runtime, layout: Layout) -> str | None:
    """Why `runtime` cannot run a `layout` graph here, or None when it can."""
    if runtime == "opencv":
        import cv2

        major = int(cv2.__version__.split(".")[0])
        if layout == "end2end" and major < OPENCV_MIN_END2END:
            return (f"OpenCV {cv2.__version__} decodes end2end YOLO graphs wrongly (about 18 % of rows in 4.14; "
                    f"4.10 cannot parse TopK); end2end needs OpenCV >= {OPENCV_MIN_END2END} or onnxruntime")
        return None
    try:
        importlib.import_module("onnxruntime")  # importable, not merely installed
    except ImportError:
        return "onnxruntime is not installed (pip install 'edge-omen[onnxruntime]')"
    return None


def require_support(info: YoloSegInfo, runtime: Runtime) -> None:
    if runtime not in RUNTIMES:
        raise Unavailable(f"unknown segmenter runtime {runtime!r}", f"one of {', '.join(RUNTIMES)}")
    why = support(runtime, info.layout)
    if why:
        raise Unavailable(f"cannot run {info.path} ({info.layout} layout) with {runtime}: {why}",
                          "set segment.runtime to the other runtime")


class OpenCVBackend:
    name: Runtime = "opencv"

    def __init__(self, path: str | os.PathLike[str], input_name: str, threads: int) -> None:
        import cv2

        cv2.setNumThreads(threads)
        try:
            self.net = cv2.dnn.readNetFromONNX(str(path))
        except cv2.error as e:
            raise BadInput(f"OpenCV DNN {cv2.__version__} cannot load {path}: {_first_line(e)}",
                           "try segment.runtime = 'onnxruntime'; export with opset <= 19") from None
        self.input_name = input_name

    def run(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        try:
            self.net.setInput(batch, self.input_name)
            out0, out1 = self.net.forward(list(OUTPUT_NAMES))
        except cv2.error as e:
            raise BadInput(f"OpenCV DNN cannot run the segmenter: {_first_line(e)}") from None
        return np.asarray(out0), np.asarray(out1)


class OnnxRuntimeBackend:
    name: Runtime = "onnxruntime"

    def __init__(self, path: str | os.PathLike[str], input_name: str, threads: int) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3  # errors only; warnings about unused initializers are noise
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own untyped errors
            raise BadInput(f"onnxruntime cannot load {path}: {_first_line(e)}") from None
        names = [o.name for o in self.session.get_outputs()]
        self.outputs = list(OUTPUT_NAMES) if set(OUTPUT_NAMES) <= set(names) else names[:2]
        self.input_name = input_name

    def run(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        try:
            out0, out1 = self.session.run(self.outputs, {self.input_name: batch})
        except Exception as e:
            raise BadInput(f"onnxruntime cannot run the segmenter: {_first_line(e)}") from None
        return out0, out1


class GraphRunner:
    """One backend for one YOLO-seg file: batching and a start-up probe of the output shapes."""

    def __init__(self, info: YoloSegInfo, runtime: Runtime, threads: int = 2) -> None:
        require_support(info, runtime)
        self.info = info
        cls = OpenCVBackend if runtime == "opencv" else OnnxRuntimeBackend
        self.backend: Backend = cls(info.path, info.input_name, threads)
        self.chunk = info.batch  # None: dynamic, the whole batch at once
        self._probe()

    @property
    def runtime(self) -> Runtime:
        return self.backend.name

    def run(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, 3, H, W) float32 -> output0 (B, ...), output1 (B, nm, H/4, W/4)."""
        if self.chunk is None or len(batch) == self.chunk:
            return self.backend.run(np.ascontiguousarray(batch))
        outs0, outs1 = [], []
        for start in range(0, len(batch), self.chunk):
            part = batch[start:start + self.chunk]
            n = len(part)
            if n < self.chunk:
                part = np.concatenate([part, np.zeros((self.chunk - n, *part.shape[1:]), part.dtype)])
            o0, o1 = self.backend.run(np.ascontiguousarray(part))
            outs0.append(o0[:n])
            outs1.append(o1[:n])
        return np.concatenate(outs0), np.concatenate(outs1)

    def _probe(self) -> None:
        info = self.info
        h, w = info.imgsz
        b = self.chunk or 1
        out0, out1 = self.backend.run(np.zeros((b, 3, h, w), np.float32))
        where = f"{info.path} on {self.runtime}"
        check_output0(tuple(out0.shape), info.layout, info.nc, info.nm, where)
        if out0.shape[0] != b:
            raise BadInput(f"{where}: output0 has batch {out0.shape[0]} for an input batch of {b}")
        if out1.ndim != 4 or out1.shape[0] != b or out1.shape[1] != info.nm:
            raise BadInput(f"{where}: output1 has shape {list(out1.shape)}, expected mask prototypes "
                           f"({b}, {info.nm}, h, w)")
        if info.layout == "v8":
            strides = [8 * 2**i for i in range(8) if 8 * 2**i <= info.stride]  # P3 .. P5 (P6 for stride 64)
            anchors = sum((h // s) * (w // s) for s in strides)
            if out0.shape[2] != anchors:
                raise BadInput(f"{where}: output0 has {out0.shape[2]} anchors; a {h}x{w} input at strides "
                               f"{', '.join(map(str, strides))} has {anchors}")


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    # OpenCV puts the useful part on the line with "error:"; keep one line either way.
    for ln in lines:
        if "error:" in ln:
            return ln[ln.index("error:") + 6:].strip()[:300]
    return (lines[0] if lines else type(e).__name__)[:300]
