"""The segmenter the pseudo-label filter asks for masks, and its implementation on a YOLO-seg ONNX file.

`segment(images_by_camera, class_names)` returns, per camera, the instances of the requested classes
(best first) with boolean masks at that camera's resolution. `class_names` is the prompt: the
classes to return, chosen among the model's vocabulary (the names it was exported with). A requested
name the model does not know is reported in `Segmentation.unknown`, with the vocabulary, never
dropped silently; the caller decides whether that is an error (`require_known()` makes it one).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ..errors import BadInput
from . import decode, selftest
from .instance import Instance
from .letterbox import Letterbox, to_input
from .runtime import GraphRunner, Runtime, require_support
from .yolo import YoloSegInfo, read_yolo_seg

if TYPE_CHECKING:
    from ..config import SegmentConfig

__all__ = ["Instance", "OnnxSegmenter", "Segmentation", "Segmenter", "UnknownClasses"]


class UnknownClasses(BadInput):
    def __init__(self, unknown: Sequence[str], vocabulary: Sequence[str], where: str = "the segmenter") -> None:
        super().__init__(f"{where} does not know class(es) {', '.join(unknown)}; its vocabulary: "
                         f"{', '.join(vocabulary)}",
                         "export a model prompted with these class names (docs/segmenter.md)")
        self.unknown = tuple(unknown)
        self.vocabulary = tuple(vocabulary)


@dataclass(frozen=True)
class Segmentation(Mapping[str, list[Instance]]):
    """camera -> instances (best first); also what was asked and what the model could not answer."""

    instances: dict[str, list[Instance]]
    requested: tuple[str, ...]
    unknown: tuple[str, ...]  # requested names not in the vocabulary
    vocabulary: tuple[str, ...]  # the model's class names

    def __getitem__(self, camera: str) -> list[Instance]:
        return self.instances[camera]

    def __iter__(self) -> Iterator[str]:
        return iter(self.instances)

    def __len__(self) -> int:
        return len(self.instances)

    def require_known(self) -> Segmentation:
        if self.unknown:
            raise UnknownClasses(self.unknown, self.vocabulary)
        return self

    def counts(self) -> dict[str, dict[str, int]]:
        return {cam: {c: sum(i.label == c for i in insts) for c in self.requested if c not in self.unknown}
                for cam, insts in self.instances.items()}


class Segmenter(Protocol):
    vocabulary: tuple[str, ...]

    def segment(self, images_by_camera: Mapping[str, np.ndarray],
                class_names: Sequence[str] | None = None) -> Segmentation: ...


class OnnxSegmenter:
    """A YOLO-seg ONNX export (Ultralytics' "v8" or "end2end" layout) on OpenCV DNN or onnxruntime."""

    def __init__(self, path: str | os.PathLike[str], runtime: Runtime = "opencv", score_threshold: float = 0.25,
                 nms_iou: float = 0.7, threads: int = 2, self_test: bool = True) -> None:
        self.info: YoloSegInfo = read_yolo_seg(path)
        require_support(self.info, runtime)
        if self_test:
            selftest.check(runtime, self.info.layout, threads)
        self.runner = GraphRunner(self.info, runtime, threads)
        self.score_threshold = score_threshold
        self.nms_iou = nms_iou

    @classmethod
    def from_config(cls, cfg: SegmentConfig) -> OnnxSegmenter:
        """The segmenter `[segment]` of the configuration names."""
        return cls(cfg.model, cfg.runtime, cfg.score_threshold, cfg.nms_iou, cfg.threads)

    @property
    def vocabulary(self) -> tuple[str, ...]:
        return self.info.names

    @property
    def runtime(self) -> Runtime:
        return self.runner.runtime

    def raw(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, list[Letterbox]]:
        """Letterbox BGR images, run the graph: output0, output1 (batch first) and each placement."""
        for i, img in enumerate(images):
            if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise BadInput(f"image {i} is {getattr(img, 'shape', type(img).__name__)}"
                               f"{' ' + str(img.dtype) if isinstance(img, np.ndarray) else ''}, "
                               "expected an (h, w, 3) uint8 BGR array")
        batch, boxes = to_input(list(images), self.info.imgsz)
        out0, out1 = self.runner.run(batch)
        return out0, out1, boxes

    def segment(self, images_by_camera: Mapping[str, np.ndarray],
                class_names: Sequence[str] | None = None) -> Segmentation:
        names = self.info.names
        requested = tuple(names if class_names is None else dict.fromkeys(class_names))
        unknown = tuple(c for c in requested if c not in names)
        keep = np.array([n in requested for n in names])
        cams = list(images_by_camera)
        result: dict[str, list[Instance]] = {cam: [] for cam in cams}
        if cams and keep.any():
            out0, out1, boxes = self.raw([images_by_camera[c] for c in cams])
            for i, cam in enumerate(cams):
                det = decode.select(self.info.layout, out0[i], self.info.nc, self.score_threshold, self.nms_iou, keep)
                result[cam] = decode.instances(det, out1[i], boxes[i], names)
        return Segmentation(result, requested, unknown, names)

