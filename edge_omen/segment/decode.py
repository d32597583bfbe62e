"""From a YOLO-seg model's raw outputs to instances with boolean masks at the camera's resolution.

1. Select detections (in model-input pixels):
   - "v8": output0 (4+nc+32, N). Best class per anchor, keep score > conf (and a requested class),
     then class-aware greedy NMS with cv2.dnn.NMSBoxesBatched on float [x, y, w, h] boxes, as
     Ultralytics' non_max_suppression (max_nms 30000 candidates, max_det kept).
   - "end2end": output0 (max_det, 6+32), top-k already done in the graph. Drop rows that repeat an
     anchor (same box and coefficients, another class: the graph's second top-k allows it; the
     higher score wins), then keep score > conf and a requested class.
   The best class is chosen among all the model's classes before the request filters them (as
   Ultralytics' `classes=` does): a box the model calls a truck is not returned as a car.
2. Masks, Ultralytics' process_mask + scale_masks: logits = coefficients @ prototypes, cropped to
   the box at prototype resolution, bilinear upsample (align_corners=False) to input size,
   logit > 0; then the letterbox padding is cut off and the mask is resized bilinearly to the camera
   image, > 0.5. Both resizes are computed only inside the box's window, with exact separable
   bilinear weights (every pixel outside the window is provably False), so the cost is per box, not
   per image.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from .instance import Instance
from .letterbox import Letterbox
from .yolo import Layout

MAX_NMS = 30000  # candidates NMS looks at (Ultralytics' max_nms)
MAX_DET = 300  # detections kept per image (Ultralytics' max_det)


@dataclass(frozen=True)
class Detections:
    """Selected detections of one image in model-input pixels, best first."""

    boxes: np.ndarray  # (K, 4) float32 x1, y1, x2, y2
    scores: np.ndarray  # (K,) float32
    classes: np.ndarray  # (K,) int64
    coefs: np.ndarray  # (K, nm) float32

    def __len__(self) -> int:
        return len(self.scores)


def select(layout: Layout, output0: np.ndarray, nc: int, conf: float, iou: float,
           keep: np.ndarray | None = None, max_det: int = MAX_DET) -> Detections:
    """output0 of ONE image: (4+nc+nm, N) for "v8", (rows, 6+nm) for "end2end". keep: (nc,) bool."""
    if layout == "v8":
        return select_v8(output0, nc, conf, iou, keep, max_det)
    return select_end2end(output0, nc, conf, keep, max_det)


def select_v8(output0: np.ndarray, nc: int, conf: float, iou: float, keep: np.ndarray | None = None,
              max_det: int = MAX_DET) -> Detections:
    scores = output0[4:4 + nc]  # (nc, N)
    best = scores.max(0)
    cls = scores.argmax(0)
    ok = best > conf
    if keep is not None:
        ok &= keep[cls]
    idx = np.flatnonzero(ok)
    if len(idx) > MAX_NMS:
        idx = idx[np.argsort(-best[idx], kind="stable")[:MAX_NMS]]
    xywh = output0[:4, idx].T.astype(np.float64)  # (K, 4) cx, cy, w, h
    rects = np.concatenate([xywh[:, :2] - xywh[:, 2:] / 2, xywh[:, 2:]], 1)  # x, y, w, h
    if len(idx):
        kept = np.asarray(cv2.dnn.NMSBoxesBatched(rects, best[idx].astype(np.float32), cls[idx].astype(np.int32),
                                                  float(conf), float(iou)), np.int64).reshape(-1)[:max_det]
    else:
        kept = np.zeros(0, np.int64)
    sel = idx[kept]
    boxes = np.concatenate([rects[kept, :2], rects[kept, :2] + rects[kept, 2:]], 1).astype(np.float32)
    return Detections(boxes, best[sel].astype(np.float32), cls[sel].astype(np.int64),
                      np.ascontiguousarray(output0[4 + nc:, sel].T, np.float32))


def select_end2end(output0: np.ndarray, nc: int, conf: float, keep: np.ndarray | None = None,
                   max_det: int = MAX_DET) -> Detections:
    rows = output0[np.isfinite(output0).all(1)]
    rows = rows[np.argsort(-rows[:, 4], kind="stable")]
    # The same anchor twice (another class): identical box and coefficients. Keep its best row.
    _, first = np.unique(np.ascontiguousarray(rows[:, [0, 1, 2, 3, *range(6, rows.shape[1])]]), axis=0,
                         return_index=True)
    rows = rows[np.sort(first)]
    cls = np.rint(rows[:, 5]).astype(np.int64)
    ok = (rows[:, 4] > conf) & (cls >= 0) & (cls < nc)
    if keep is not None:
        ok[ok] &= keep[cls[ok]]
    rows, cls = rows[ok][:max_det], cls[ok][:max_det]
    return Detections(rows[:, :4].astype(np.float32), rows[:, 4].astype(np.float32), cls,
                      np.ascontiguousarray(rows[:, 6:], np.float32))


def instances(det: Detections, protos: np.ndarray, lb: Letterbox, names: tuple[str, ...]) -> list[Instance]:
    """Masks and camera-pixel boxes for one image's detections. protos: (nm, mh, mw).
    A detection whose mask is empty at camera resolution is dropped (it can match nothing)."""
    nm, mh, mw = protos.shape
    (h_in, w_in), (h0, w0) = lb.dst_hw, lb.src_hw
    nh, nw = lb.new_hw
    cam_boxes = lb.boxes_to_source(det.boxes)
    out = []
    for k in range(len(det)):
        x1, y1, x2, y2 = (float(v) for v in det.boxes[k])
        # 1. crop at prototype resolution: column c kept when x1·mw/w_in <= c < x2·mw/w_in (crop_mask)
        cx0, cx1 = _crop_range(x1 * mw / w_in, x2 * mw / w_in, mw)
        cy0, cy1 = _crop_range(y1 * mh / h_in, y2 * mh / h_in, mh)
        if cx0 >= cx1 or cy0 >= cy1:
            continue
        logits = (det.coefs[k] @ protos[:, cy0:cy1, cx0:cx1].reshape(nm, -1)).reshape(cy1 - cy0, cx1 - cx0)
        # 2. bilinear upsample to input size, only where it can be non-zero; threshold the logits
        ix0, wx = _weights(w_in, mw, cx0, cx1)
        iy0, wy = _weights(h_in, mh, cy0, cy1)
        m_in = (wy @ logits @ wx.T) > 0  # (rows, cols) window of the input-size mask at (ix0, iy0)
        if not m_in.any():
            continue
        rows, cols = np.flatnonzero(m_in.any(1)), np.flatnonzero(m_in.any(0))
        m_in = m_in[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        ix0, iy0 = ix0 + int(cols[0]), iy0 + int(rows[0])
        # 3. cut the padding off and resize to the camera image, again only inside the window
        jx0, jx1 = max(ix0 - lb.left, 0), min(ix0 + m_in.shape[1] - lb.left, nw)
        jy0, jy1 = max(iy0 - lb.top, 0), min(iy0 + m_in.shape[0] - lb.top, nh)
        if jx0 >= jx1 or jy0 >= jy1:
            continue
        src = m_in[jy0 + lb.top - iy0:jy1 + lb.top - iy0, jx0 + lb.left - ix0:jx1 + lb.left - ix0]
        u0, ux = _weights(w0, nw, jx0, jx1)
        v0, vy = _weights(h0, nh, jy0, jy1)
        roi = (vy @ src.astype(np.float32) @ ux.T) > 0.5
        if not roi.any():
            continue
        rows, cols = np.flatnonzero(roi.any(1)), np.flatnonzero(roi.any(0))
        roi = roi[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        bx = cam_boxes[k]
        out.append(Instance(names[int(det.classes[k])], float(det.scores[k]),
                            (float(bx[0]), float(bx[1]), float(bx[2]), float(bx[3])), (h0, w0),
                            (u0 + int(cols[0]), v0 + int(rows[0])), np.ascontiguousarray(roi)))
    return out


def _crop_range(lo: float, hi: float, n: int) -> tuple[int, int]:
    """Integer indices c with lo <= c < hi, within [0, n)."""
    return max(int(np.ceil(lo)), 0), min(int(np.ceil(hi)), n)


@lru_cache(maxsize=64)
def _sources(n_out: int, n_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear resize n_in -> n_out samples, align_corners=False (torch's F.interpolate, cv2.resize):
    output i reads inputs i0[i] and i1[i] with weights 1 - lam[i] and lam[i]."""
    src = np.maximum((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    lam = src - i0
    for a in (i0, i1, lam):
        a.setflags(write=False)
    return i0, i1, lam


def _weights(n_out: int, n_in: int, lo: int, hi: int) -> tuple[int, np.ndarray]:
    """The rows of the (n_out, n_in) bilinear resize matrix that touch inputs [lo, hi), restricted to
    those inputs: (first output index, W (outputs, hi - lo) float32). Every other output reads only
    inputs outside [lo, hi)."""
    i0, i1, lam = _sources(n_out, n_in)
    touch = ((i0 >= lo) & (i0 < hi) & (lam < 1)) | ((i1 >= lo) & (i1 < hi) & (lam > 0))
    hit = np.flatnonzero(touch)
    if not len(hit):
        return 0, np.zeros((0, hi - lo), np.float32)
    o0, o1 = int(hit[0]), int(hit[-1]) + 1
    w = np.zeros((o1 - o0, hi - lo), np.float32)
    r = np.arange(o1 - o0)
    a, b, t = i0[o0:o1], i1[o0:o1], lam[o0:o1]
    in_a, in_b = (a >= lo) & (a < hi), (b >= lo) & (b < hi)
    np.add.at(w, (r[in_a], a[in_a] - lo), (1 - t[in_a]).astype(np.float32))
    np.add.at(w, (r[in_b], b[in_b] - lo), t[in_b].astype(np.float32))
    return o0, w
