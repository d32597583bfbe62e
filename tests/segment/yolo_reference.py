"""A slow, direct reference of Ultralytics' YOLO-seg postprocessing in torch, for checking decode.py.

Written from Ultralytics' non_max_suppression, process_mask (crop_mask, F.interpolate) and
scale_masks / scale_boxes, on whole images and in float64, with a plain greedy NMS loop in place of
torchvision's. It shares no code with edge_omen.segment.decode.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class RefDetection:
    cls: int
    score: float
    box_input: torch.Tensor  # (4,) x1 y1 x2 y2 in input pixels
    box_source: torch.Tensor  # (4,) in source (camera) pixels
    logits: torch.Tensor  # (H, W) cropped, upsampled mask logits at input size
    value: torch.Tensor  # (h0, w0) bilinear value of the thresholded input mask at camera size

    @property
    def mask(self) -> torch.Tensor:
        return self.value > 0.5


def greedy_nms(boxes: torch.Tensor, scores: torch.Tensor, iou: float) -> list[int]:
    order = torch.argsort(scores, descending=True, stable=True).tolist()
    keep: list[int] = []
    for i in order:
        if all(_iou(boxes[i], boxes[j]) <= iou for j in keep):
            keep.append(i)
    return keep


def _iou(a: torch.Tensor, b: torch.Tensor) -> float:
    w = (torch.minimum(a[2], b[2]) - torch.maximum(a[0], b[0])).clamp(min=0)
    h = (torch.minimum(a[3], b[3]) - torch.maximum(a[1], b[1])).clamp(min=0)
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def select_v8(output0, nc: int, conf: float, iou: float, classes: set[int] | None = None):
    """output0 (4+nc+nm, N) of one image -> rows (box xyxy, score, cls, coefs), best first."""
    x = torch.as_tensor(output0, dtype=torch.float64).T  # (N, 4+nc+nm)
    xy, wh = x[:, :2], x[:, 2:4]
    boxes = torch.cat([xy - wh / 2, xy + wh / 2], 1)
    score, cls = x[:, 4:4 + nc].max(1)
    ok = score > conf
    if classes is not None:
        ok &= torch.tensor([int(c) in classes for c in cls])
    boxes, score, cls, coefs = boxes[ok], score[ok], cls[ok], x[ok, 4 + nc:]
    keep: list[int] = []
    for c in cls.unique().tolist():  # class-aware: NMS within each class
        idx = torch.nonzero(cls == c).flatten()
        keep += [int(idx[k]) for k in greedy_nms(boxes[idx], score[idx], iou)]
    keep.sort(key=lambda i: -float(score[i]))
    return [(boxes[i], float(score[i]), int(cls[i]), coefs[i]) for i in keep]


def select_end2end(output0, nc: int, conf: float, classes: set[int] | None = None):
    x = torch.as_tensor(output0, dtype=torch.float64)
    rows = []
    seen: list[torch.Tensor] = []
    for i in torch.argsort(x[:, 4], descending=True, stable=True).tolist():
        r = x[i]
        key = torch.cat([r[:4], r[6:]])
        if any(torch.equal(key, s) for s in seen):
            continue  # the same anchor again, with another class
        seen.append(key)
        c = int(round(float(r[5])))
        if float(r[4]) > conf and 0 <= c < nc and (classes is None or c in classes):
            rows.append((r[:4], float(r[4]), c, r[6:]))
    return rows


def masks(rows, protos, imgsz: tuple[int, int], src_hw: tuple[int, int]) -> list[RefDetection]:
    """Ultralytics process_mask(upsample=True) + scale_masks + scale_boxes."""
    p = torch.as_tensor(protos, dtype=torch.float64)
    nm, mh, mw = p.shape
    ih, iw = imgsz
    h0, w0 = src_hw
    gain = min(ih / h0, iw / w0)
    pad_w, pad_h = (iw - round(w0 * gain)) / 2, (ih - round(h0 * gain)) / 2
    top, left = round(pad_h - 0.1), round(pad_w - 0.1)
    bottom, right = ih - round(pad_h + 0.1), iw - round(pad_w + 0.1)
    out = []
    for box, score, cls, coef in rows:
        m = (coef @ p.reshape(nm, -1)).reshape(mh, mw)
        db = box * torch.tensor([mw / iw, mh / ih, mw / iw, mh / ih], dtype=torch.float64)
        r = torch.arange(mw, dtype=torch.float64)[None, :]
        c = torch.arange(mh, dtype=torch.float64)[:, None]
        m = m * ((r >= db[0]) & (r < db[2]) & (c >= db[1]) & (c < db[3]))  # crop_mask
        logits = F.interpolate(m[None, None], (ih, iw), mode="bilinear", align_corners=False)[0, 0]
        binary = (logits > 0).double()[top:bottom, left:right]
        value = F.interpolate(binary[None, None], (h0, w0), mode="bilinear", align_corners=False)[0, 0]
        src = box.clone()
        src[[0, 2]] = ((src[[0, 2]] - left) / gain).clamp(0, w0)
        src[[1, 3]] = ((src[[1, 3]] - top) / gain).clamp(0, h0)
        out.append(RefDetection(cls, score, box, src, logits, value))
    return [d for d in out if d.mask.any()]
