"""Assignment and losses of the simulated-world segmenter (YOLOv8/YOLO26-style, written small).

Per image and ground-truth instance g, candidate anchors are those whose centre lies in g's box (an
instance too small to hold one gets its nearest stride-8 anchor). Each candidate n has the
task-aligned metric t = s^0.5 · IoU^6 (s: the predicted score of g's class, IoU of the predicted
box with g's; Ultralytics' TaskAlignedAssigner). Then:
- one-to-many: the top 10 candidates per instance are positives (an anchor claimed twice goes to
  the instance it overlaps most); class targets are t normalised per instance to its best IoU;
- one-to-one: only the single best candidate per instance (by the one-to-one branch's scores) is
  positive, so the end2end head learns to score one anchor per object and needs no NMS.
Losses: BCE on both class branches (sum over anchors / sum of targets), 1 − GIoU on positives' boxes
weighted by their targets, and per positive the BCE of its mask logits (coefficients @ prototypes)
against the instance's coverage at prototype resolution, averaged inside the instance's box
(Ultralytics' single-mask loss). Gains as Ultralytics': box 7.5, class 0.5, mask 7.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .data import Target
from .net import RawOutput, dist_to_xyxy

TOPK = 10  # positives per instance, one-to-many
MASK_TOPK = 3  # of those, how many also train the mask (the best aligned)
ALPHA, BETA = 0.5, 6.0  # task-aligned metric exponents
GAIN_BOX, GAIN_CLS, GAIN_MASK = 7.5, 0.5, 7.5


@dataclass
class LossParts:
    box: float
    cls_o2m: float
    cls_o2o: float
    mask: float
    positives: int


def seg_loss(out: RawOutput, targets: list[Target], anchors: torch.Tensor, strides: torch.Tensor
             ) -> tuple[torch.Tensor, LossParts]:
    """out: the batch's raw predictions; anchors (N, 2), strides (N, 1)."""
    b, n, nc = out.cls_o2m.shape
    cls_t_m = torch.zeros_like(out.cls_o2m)  # (B, N, nc)
    cls_t_o = torch.zeros_like(out.cls_o2o)
    box_terms, box_w, mask_terms = [], [], []
    n_pos = 0
    boxes_all = dist_to_xyxy(out.dist, anchors)  # (B, N, 4)
    for i, t in enumerate(targets):
        if not len(t.classes):
            continue
        gt = torch.from_numpy(t.boxes)  # (G, 4)
        cls = torch.from_numpy(t.classes)  # (G,)
        pred = boxes_all[i]  # (N, 4)
        with torch.no_grad():
            iou = box_iou(gt, pred).clamp(min=0)  # (G, N)
            cand = _candidates(gt, anchors, strides)  # (G, N) bool
            s_m = out.cls_o2m[i].sigmoid()[:, cls].T  # (G, N)
            s_o = out.cls_o2o[i].sigmoid()[:, cls].T
            pos_m, tgt_m = _assign(s_m, iou, cand, TOPK)
            pos_o, tgt_o = _assign(s_o, iou, cand, 1)
        g_m, a_m = pos_m.nonzero(as_tuple=True)  # instance, anchor of each one-to-many positive
        cls_t_m[i, a_m, cls[g_m]] = tgt_m[g_m, a_m]
        g_o, a_o = pos_o.nonzero(as_tuple=True)
        cls_t_o[i, a_o, cls[g_o]] = tgt_o[g_o, a_o]
        w = tgt_m[g_m, a_m]
        box_terms.append((1.0 - giou(pred[a_m], gt[g_m])) * w)
        box_w.append(w)
        n_pos += len(a_m)
        # masks: the MASK_TOPK best-aligned positives of each instance
        keep = _best_per_group(g_m, w, MASK_TOPK)
        mask_terms.append(_mask_loss(out.coef[i, a_m[keep]], out.protos[i], torch.from_numpy(t.masks)[g_m[keep]],
                                     gt[g_m[keep]], out.protos.shape[-2:], _input_hw(out)))
    norm_m = cls_t_m.sum().clamp(min=1.0)
    norm_o = cls_t_o.sum().clamp(min=1.0)
    loss_cls_m = F.binary_cross_entropy_with_logits(out.cls_o2m, cls_t_m, reduction="sum") / norm_m
    loss_cls_o = F.binary_cross_entropy_with_logits(out.cls_o2o, cls_t_o, reduction="sum") / norm_o
    zero = out.dist.sum() * 0.0
    loss_box = torch.cat(box_terms).sum() / torch.cat(box_w).sum().clamp(min=1e-6) if box_terms else zero
    loss_mask = torch.cat(mask_terms).mean() if mask_terms else zero
    total = GAIN_BOX * loss_box + GAIN_CLS * (loss_cls_m + loss_cls_o) + GAIN_MASK * loss_mask
    return total, LossParts(float(loss_box.detach()), float(loss_cls_m.detach()), float(loss_cls_o.detach()),
                           float(loss_mask.detach()), n_pos)


def _input_hw(out: RawOutput) -> tuple[int, int]:
    mh, mw = out.protos.shape[-2:]
    return 4 * mh, 4 * mw


def _candidates(gt: torch.Tensor, anchors: torch.Tensor, strides: torch.Tensor) -> torch.Tensor:
    """(G, N): anchor centre inside the instance's box; else, for an instance holding none, its nearest
    stride-8 anchor."""
    x, y = anchors[:, 0], anchors[:, 1]
    inside = (x[None] >= gt[:, :1]) & (x[None] < gt[:, 2:3]) & (y[None] >= gt[:, 1:2]) & (y[None] < gt[:, 3:4])
    empty = ~inside.any(1)
    if empty.any():
        centre = (gt[empty, :2] + gt[empty, 2:]) / 2  # (E, 2)
        d = torch.cdist(centre, anchors)  # (E, N)
        d[:, strides[:, 0] != 8] = float("inf")
        rows = empty.nonzero(as_tuple=True)[0]
        inside[rows, d.argmin(1)] = True
    return inside


def _assign(score: torch.Tensor, iou: torch.Tensor, cand: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k candidates per instance by the aligned metric; an anchor claimed by several instances
    stays with the one it overlaps most. Returns positives (G, N) and normalised targets (G, N)."""
    metric = score.pow(ALPHA) * iou.pow(BETA) * cand
    metric = metric + cand * 1e-9  # an all-zero row still picks among its candidates
    top = metric.topk(min(k, metric.shape[1]), dim=1).indices  # (G, k)
    pos = torch.zeros_like(cand)
    pos.scatter_(1, top, True)
    pos &= cand
    several = pos.sum(0) > 1
    if several.any():
        best = (iou * pos).argmax(0)  # (N,)
        pos[:, several] = False
        pos[best[several], several.nonzero(as_tuple=True)[0]] = True
    m = metric * pos
    # normalise per instance: its best positive gets its best IoU (TaskAlignedAssigner's target)
    norm = m / m.amax(1, keepdim=True).clamp(min=1e-12) * (iou * pos).amax(1, keepdim=True)
    return pos, norm


def _best_per_group(group: torch.Tensor, weight: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k largest `weight` entries within each `group` value."""
    order = torch.argsort(weight, descending=True)
    seen: dict[int, int] = {}
    keep = []
    for j in order.tolist():
        g = int(group[j])
        if seen.get(g, 0) < k:
            seen[g] = seen.get(g, 0) + 1
            keep.append(j)
    return torch.tensor(keep, dtype=torch.long)


def _mask_loss(coef: torch.Tensor, protos: torch.Tensor, target: torch.Tensor, boxes: torch.Tensor,
               proto_hw: tuple[int, int], input_hw: tuple[int, int]) -> torch.Tensor:
    """Per positive: mean BCE inside its instance's box at prototype resolution. coef (P, 32),
    protos (32, mh, mw), target (P, mh, mw), boxes (P, 4) input pixels -> (P,)."""
    mh, mw = proto_hw
    logits = (coef @ protos.reshape(protos.shape[0], -1)).reshape(-1, mh, mw)  # (P, mh, mw)
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    scale = torch.tensor([mw / input_hw[1], mh / input_hw[0]] * 2)
    db = boxes * scale
    c = torch.arange(mw, dtype=torch.float32)[None, None, :]
    r = torch.arange(mh, dtype=torch.float32)[None, :, None]
    # crop with at least one prototype pixel, so tiny instances still get a mask signal
    x1, y1 = db[:, 0, None, None].floor(), db[:, 1, None, None].floor()
    x2 = torch.maximum(db[:, 2, None, None], x1 + 1)
    y2 = torch.maximum(db[:, 3, None, None], y1 + 1)
    crop = ((c >= x1) & (c < x2) & (r >= y1) & (r < y2)).float()
    return (bce * crop).sum((1, 2)) / crop.sum((1, 2)).clamp(min=1.0)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(A, 4), (B, 4) xyxy -> (A, B)."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(-1)
    return inter / (area_a[:, None] + area_b[None, :] - inter + 1e-9)


def giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Elementwise generalised IoU of (P, 4) with (P, 4)."""
    lt = torch.maximum(a[:, :2], b[:, :2])
    rb = torch.minimum(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(-1)
    union = area_a + area_b - inter + 1e-9
    hull = (torch.maximum(a[:, 2:], b[:, 2:]) - torch.minimum(a[:, :2], b[:, :2])).clamp(min=0).prod(-1) + 1e-9
    return inter / union - (hull - union) / hull
