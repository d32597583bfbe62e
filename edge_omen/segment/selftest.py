"""Start-up self-test: decode a built-in tiny graph of each layout and compare with what torch computed.

The two graphs (`selftest/v8.onnx`, `selftest/end2end.onnx`, a few hundred kB) are SegNets with fixed
random weights and the real export heads: the end2end one holds the TopK / integer division / Gather
chain that OpenCV 4.14 gets wrong on about 18 % of rows. Each file carries in its metadata
(`edge_omen_selftest`) the detections that torch's raw outputs decode to on `selftest_image()`.
`check(runtime, layout)` runs the same image through the chosen runtime and the real decoder and
raises Unavailable, naming the first disagreement, when they differ. It runs once per process and
(runtime, layout), in tens of milliseconds.

`build(layout)` (needs torch) remakes a graph; tests check that a rebuild expects what is shipped.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import Unavailable
from .yolo import Layout, read_yolo_seg

SELFTEST_DIR = Path(__file__).parent / "selftest"
METADATA_KEY = "edge_omen_selftest"
IMAGE_HW = (90, 100)  # letterboxed into 64 x 96 with padding on both sides
IMGSZ = (64, 96)
CONF, IOU = 0.25, 0.5
SEEDS = range(200)
BOX_TOL_PX, SCORE_TOL = 0.05, 1e-3


def selftest_path(layout: Layout) -> Path:
    return SELFTEST_DIR / f"{layout}.onnx"


def selftest_image() -> np.ndarray:
    """A fixed (90, 100, 3) BGR picture: gradients and three blocks, the same on every machine."""
    h, w = IMAGE_HW
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x * 255 // (w - 1)), (y * 255 // (h - 1)), ((x + y) * 3) % 256], -1).astype(np.uint8)
    img[10:40, 12:45] = (30, 200, 60)
    img[50:85, 55:95] = (220, 40, 40)
    img[20:60, 70:80] = (250, 250, 250)
    return img


def decoded(runtime: str, path: Path, threads: int = 1) -> list[dict[str, Any]]:
    """What the runtime and the decoder make of selftest_image() with `path`."""
    from .segmenter import OnnxSegmenter

    seg = OnnxSegmenter(path, runtime, CONF, IOU, threads, self_test=False)  # type: ignore[arg-type]
    insts = seg.segment({"cam": selftest_image()})["cam"]
    return [_row(i) for i in insts]


def compare(got: list[dict[str, Any]], want: list[dict[str, Any]]) -> str | None:
    """The first disagreement between two decodes, or None."""
    if len(got) != len(want):
        return f"{len(got)} detections, expected {len(want)}"
    for k, (g, w) in enumerate(zip(got, want)):
        if g["class"] != w["class"]:
            return f"detection {k}: class {g['class']}, expected {w['class']}"
        if abs(g["score"] - w["score"]) > SCORE_TOL:
            return f"detection {k}: score {g['score']:.4f}, expected {w['score']:.4f}"
        if max(abs(a - b) for a, b in zip(g["box"], w["box"])) > BOX_TOL_PX:
            return f"detection {k}: box {g['box']}, expected {w['box']}"
        if abs(g["area"] - w["area"]) > max(3, 0.02 * w["area"]):
            return f"detection {k}: mask of {g['area']} pixels, expected {w['area']}"
    return None


def check(runtime: str, layout: Layout, threads: int = 1) -> None:
    """Raise Unavailable unless `runtime` decodes the built-in `layout` graph as torch did."""
    problem = _check(runtime, layout, threads)
    if problem:
        raise Unavailable(f"segmenter self-test failed on {runtime} ({layout} layout): {problem}",
                          "this runtime computes that graph wrongly; use the other segment.runtime")


@cache
def _check(runtime: str, layout: Layout, threads: int) -> str | None:
    path = selftest_path(layout)
    want = ast.literal_eval(read_yolo_seg(path).onnx.metadata[METADATA_KEY])["detections"]
    return compare(decoded(runtime, path, threads), want)


def _row(inst: Any) -> dict[str, Any]:
    return {"class": inst.label, "score": round(inst.score, 5), "box": [round(v, 3) for v in inst.box],
            "area": inst.area}


# --- building the graphs (development; needs torch) -----------------------------------------------------


def build(layout: Layout) -> bytes:
    """The self-test graph of `layout`: the first seed whose decode has safe margins everywhere."""
    for seed in SEEDS:
        data = _try_seed(layout, seed)
        if data is not None:
            return data
    raise RuntimeError(f"no seed in {SEEDS} gives a self-test graph with safe margins for {layout}")


def selftest_model(seed: int, imgsz: tuple[int, int] = IMGSZ, names: tuple[str, ...] = ("alpha", "beta", "gamma"),
                   max_det: int = 40):  # -> SegNet
    """A tiny SegNet with random weights whose class scores differ clearly across anchors and whose
    masks have real shapes (also the tests' model)."""
    import torch

    from .letterbox import to_input
    from .net import NetConfig, SegNet

    torch.manual_seed(seed)
    model = SegNet(NetConfig(names, imgsz, width=4, max_det=max_det)).eval()
    batch, _ = to_input([selftest_image()], imgsz)
    with torch.no_grad():  # spread the class logits (std 2 over anchors), random class priors
        raw = model.raw(torch.from_numpy(batch))
        for branches, logits, prior in ((model.cls_o2m, raw.cls_o2m, -4.0), (model.cls_o2o, raw.cls_o2o, -6.0)):
            for b in branches:
                b.weight.mul_(2.0 / float(logits.std(1).mean()))
                b.bias.copy_(torch.randn(len(names)) + prior)
        # prototypes with zero mean and unit spread over the image, coefficients of unit spread:
        # masks with real shapes instead of all-negative logits
        last = model.proto[-1]
        mean, std = raw.protos.mean((0, 2, 3)), raw.protos.std((0, 2, 3))
        last.weight.div_(std[:, None, None, None])
        last.bias.sub_(mean).div_(std)
        for b in model.coef:
            b.weight.mul_(1.0 / float(raw.coef.std()))
            b.bias.zero_()
    return model


def _try_seed(layout: Layout, seed: int) -> bytes | None:
    import tempfile

    import torch

    from . import decode
    from .export import export_onnx
    from .letterbox import to_input

    model = selftest_model(seed)
    names = model.cfg.names
    batch, boxes = to_input([selftest_image()], IMGSZ)
    model.export_layout = layout
    with torch.no_grad():
        out0, out1 = (t.numpy() for t in model(torch.from_numpy(batch)))
    model.export_layout = None
    if not _safe_margins(layout, out0[0], len(names)):
        return None
    det = decode.select(layout, out0[0], len(names), CONF, IOU)
    rows = [_row(i) for i in decode.instances(det, out1[0], boxes[0], names)]
    if not 3 <= len(rows) <= 20 or len({r["class"] for r in rows}) < 2:
        return None
    if any(r["area"] < 20 for r in rows):
        return None
    expected = {"seed": seed, "conf": CONF, "iou": IOU, "detections": rows}
    data = export_onnx(model, layout, {METADATA_KEY: repr(expected)},
                       description=f"edge-omen segmenter self-test graph ({layout} layout)")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "g.onnx"
        path.write_bytes(data)
        from .segmenter import OnnxSegmenter

        seg = OnnxSegmenter(path, "onnxruntime", CONF, IOU, 1, self_test=False)
        if compare([_row(i) for i in seg.segment({"cam": selftest_image()})["cam"]], rows):
            return None
    return data


def _safe_margins(layout: Layout, out0: np.ndarray, nc: int) -> bool:
    """No decision of the decode sits within rounding distance of its threshold."""
    if layout == "v8":
        best = out0[4:4 + nc].max(0)
        if np.abs(best - CONF).min() < 0.002:
            return False
        cand = best > CONF
        xywh = out0[:4, cand].T
        boxes = np.concatenate([xywh[:, :2] - xywh[:, 2:] / 2, xywh[:, :2] + xywh[:, 2:] / 2], 1)
        iou = _iou(boxes, boxes)
        np.fill_diagonal(iou, 0)
        if np.abs(iou - IOU).min(initial=1) < 0.002:
            return False
        scores = np.sort(best[cand])
        return bool(len(scores) < 2 or np.diff(scores).min() > 1e-4)
    scores = np.sort(out0[:, 4])[::-1]
    if np.abs(scores - CONF).min() < 0.002 or np.diff(scores).__abs__().min() < 1e-4:
        return False
    if scores[-1] > CONF - 0.002:  # the top-k cut must fall below the score filter, where ties cannot matter
        return False
    # some anchor appears twice (with two classes) above the filter, so the dedupe is exercised
    above = out0[out0[:, 4] > CONF]
    return len(np.unique(above[:, :4], axis=0)) < len(above)


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(-1)
    area = lambda x: (x[:, 2] - x[:, 0]) * (x[:, 3] - x[:, 1])  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter + 1e-9)


def main() -> None:
    """python -m edge_omen.segment.selftest: rebuild the shipped graphs."""
    from ..durable import atomic_write

    SELFTEST_DIR.mkdir(exist_ok=True)
    for layout in ("v8", "end2end"):
        data = build(layout)  # type: ignore[arg-type]
        atomic_write(selftest_path(layout), data)  # type: ignore[arg-type]
        print(f"wrote {selftest_path(layout)} ({len(data)} bytes)")


if __name__ == "__main__":
    main()
