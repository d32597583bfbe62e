"""The small YOLO-seg network edge-omen trains for its simulated world, exportable in both Ultralytics layouts.

Readable top to bottom: config, blocks, the network, then the two export heads. The network is a
YOLO26-style anchor-free segmenter shrunk for a CPU: a strided backbone to 1/32, a top-down feature
pyramid at strides 8, 16, 32, per level a box branch (left/top/right/bottom distances, no DFL, as
YOLO26 with reg_max=1), two class branches (one-to-many, trained for NMS; one-to-one, trained so
that top-k needs no NMS, as YOLOv10/YOLO26's end2end head) and a mask-coefficient branch; and a
prototype branch at stride 4 (32 prototypes, as Ultralytics' Proto).

Exported graphs have exactly Ultralytics' signature (`images` -> `output0`, `output1`), so the vehicle
code reads them like a real YOLO-seg export:
- "v8":      output0 (B, 4+nc+32, N): cx, cy, w, h (input pixels), sigmoid class scores, coefficients.
- "end2end": output0 (B, max_det, 6+32): x1, y1, x2, y2, score, class id (float), coefficients,
             top-k inside the graph exactly as Ultralytics' end2end postprocess does it.
- output1 (B, 32, H/4, W/4): mask prototypes, in both.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .yolo import NUM_MASKS, Layout

STRIDES = (8, 16, 32)


@dataclass(frozen=True)
class NetConfig:
    names: tuple[str, ...]  # class names in class-id order
    imgsz: tuple[int, int] = (256, 704)  # (h, w) of the letterboxed input; multiples of 32
    width: int = 16  # channels at stride 2; deeper stages are multiples of it
    max_det: int = 100  # rows of an end2end export's output0

    @property
    def nc(self) -> int:
        return len(self.names)


class ConvBN(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, k: int = 3, s: int = 1, groups: int = 1) -> None:
        super().__init__(nn.Conv2d(c_in, c_out, k, s, k // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(c_out), nn.SiLU(inplace=True))


class Block(nn.Module):
    """Residual depthwise-separable block: x + pw(dw(x))."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.dw = ConvBN(c, c, 5, groups=c)
        self.pw = ConvBN(c, c, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.pw(self.dw(x))


@dataclass
class RawOutput:
    """What the training loss needs, flattened over all levels' anchors."""

    dist: torch.Tensor  # (B, N, 4) l, t, r, b distances in input pixels (>= 0)
    cls_o2m: torch.Tensor  # (B, N, nc) logits, one-to-many branch
    cls_o2o: torch.Tensor  # (B, N, nc) logits, one-to-one branch
    coef: torch.Tensor  # (B, N, 32) mask coefficients
    protos: torch.Tensor  # (B, 32, H/4, W/4)


class SegNet(nn.Module):
    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        h, w = cfg.imgsz
        if h % 32 or w % 32:
            raise ValueError(f"imgsz {cfg.imgsz} must be multiples of 32")
        c = cfg.width
        self.s2 = ConvBN(3, c, 3, 2)
        self.s4 = nn.Sequential(ConvBN(c, 2 * c, 3, 2), Block(2 * c))
        self.s8 = nn.Sequential(ConvBN(2 * c, 4 * c, 3, 2), Block(4 * c))
        self.s16 = nn.Sequential(ConvBN(4 * c, 6 * c, 3, 2), Block(6 * c))
        self.s32 = nn.Sequential(ConvBN(6 * c, 8 * c, 3, 2), Block(8 * c), Block(8 * c))
        f = 4 * c  # pyramid width
        self.lat = nn.ModuleList([ConvBN(4 * c, f, 1), ConvBN(6 * c, f, 1), ConvBN(8 * c, f, 1)])
        self.fuse = nn.ModuleList([Block(f), Block(f)])
        # per level, shared by its four heads: depthwise 3x3 + pointwise (YOLO26's cheap head convs)
        self.stem = nn.ModuleList([nn.Sequential(ConvBN(f, f, 3, groups=f), ConvBN(f, f, 1)) for _ in STRIDES])
        self.box = nn.ModuleList([nn.Conv2d(f, 4, 1) for _ in STRIDES])
        self.cls_o2m = nn.ModuleList([nn.Conv2d(f, cfg.nc, 1) for _ in STRIDES])
        self.cls_o2o = nn.ModuleList([nn.Conv2d(f, cfg.nc, 1) for _ in STRIDES])
        self.coef = nn.ModuleList([nn.Conv2d(f, NUM_MASKS, 1) for _ in STRIDES])
        self.proto = nn.Sequential(ConvBN(f + 2 * c, NUM_MASKS, 1), ConvBN(NUM_MASKS, NUM_MASKS, 3),
                                   nn.Conv2d(NUM_MASKS, NUM_MASKS, 1))
        for branches in (self.cls_o2m, self.cls_o2o):
            for b in branches:
                nn.init.constant_(b.bias, -4.6)  # prior score 0.01, as Ultralytics' bias_init
        anchors, strides = make_anchors(cfg.imgsz)
        self.register_buffer("anchors", anchors, persistent=False)  # (N, 2) anchor centres, input pixels
        self.register_buffer("strides", strides, persistent=False)  # (N, 1)
        self.export_layout: Layout | None = None

    def raw(self, x: torch.Tensor) -> RawOutput:
        """x: (B, 3, H, W) RGB in [0, 1]."""
        p4 = self.s4(self.s2(x))
        p8 = self.s8(p4)
        p16 = self.s16(p8)
        p32 = self.s32(p16)
        f32 = self.lat[2](p32)
        f16 = self.fuse[1](self.lat[1](p16) + F.interpolate(f32, scale_factor=2.0, mode="nearest"))
        f8 = self.fuse[0](self.lat[0](p8) + F.interpolate(f16, scale_factor=2.0, mode="nearest"))
        levels = [stem(f) for stem, f in zip(self.stem, (f8, f16, f32))]

        def flat(branches: nn.ModuleList) -> torch.Tensor:
            return torch.cat([b(f).flatten(2) for b, f in zip(branches, levels)], 2).transpose(1, 2)  # (B, N, C)

        dist = F.softplus(flat(self.box)) * self.strides  # (B, N, 4)
        up = F.interpolate(f8, scale_factor=2.0, mode="nearest")  # (B, f, H/4, W/4)
        protos = self.proto(torch.cat([up, p4], 1))  # (B, 32, H/4, W/4)
        return RawOutput(dist, flat(self.cls_o2m), flat(self.cls_o2o), flat(self.coef), protos)

    def forward(self, x: torch.Tensor):  # -> RawOutput, or (output0, output1) when exporting
        out = self.raw(x)
        if self.export_layout is None:
            return out
        boxes = dist_to_xyxy(out.dist, self.anchors)  # (B, N, 4)
        if self.export_layout == "v8":
            xywh = torch.cat([(boxes[..., :2] + boxes[..., 2:]) / 2, boxes[..., 2:] - boxes[..., :2]], -1)
            output0 = torch.cat([xywh, out.cls_o2m.sigmoid(), out.coef], -1).transpose(1, 2)  # (B, 4+nc+32, N)
        else:
            output0 = end2end_topk(boxes, out.cls_o2o.sigmoid(), out.coef, self.cfg.max_det)  # (B, max_det, 38)
        return output0, out.protos


def make_anchors(imgsz: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchor centres (N, 2) in input pixels and their strides (N, 1), level by level, row-major."""
    points, strides = [], []
    for s in STRIDES:
        h, w = imgsz[0] // s, imgsz[1] // s
        ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                                indexing="ij")
        points.append(torch.stack([(xs.flatten() + 0.5) * s, (ys.flatten() + 0.5) * s], 1))
        strides.append(torch.full((h * w, 1), float(s)))
    return torch.cat(points), torch.cat(strides)


def dist_to_xyxy(dist: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """(..., N, 4) l, t, r, b distances + (N, 2) anchor points -> (..., N, 4) x1, y1, x2, y2."""
    return torch.cat([anchors - dist[..., :2], anchors + dist[..., 2:]], -1)


def end2end_topk(boxes: torch.Tensor, scores: torch.Tensor, coef: torch.Tensor, max_det: int) -> torch.Tensor:
    """Ultralytics' end2end postprocess (v10Detect/YOLO26): the top-k anchors by best class score, then
    the top-k (anchor, class) pairs among them, so one anchor can appear with two classes.
    boxes (B, N, 4), scores (B, N, nc), coef (B, N, nm) -> (B, k, 6 + nm)."""
    b, n, nc = scores.shape
    k = min(max_det, n)
    best, idx = scores.amax(-1).topk(k, dim=-1)  # (B, k)
    boxes = boxes.gather(1, idx.unsqueeze(-1).expand(-1, -1, 4))
    coef = coef.gather(1, idx.unsqueeze(-1).expand(-1, -1, coef.shape[-1]))
    scores = scores.gather(1, idx.unsqueeze(-1).expand(-1, -1, nc))  # (B, k, nc)
    top, flat = scores.flatten(1).topk(k, dim=-1)  # (B, k) over k*nc pairs
    row, cls = flat // nc, flat % nc
    boxes = boxes.gather(1, row.unsqueeze(-1).expand(-1, -1, 4))
    coef = coef.gather(1, row.unsqueeze(-1).expand(-1, -1, coef.shape[-1]))
    return torch.cat([boxes, top.unsqueeze(-1), cls.unsqueeze(-1).to(boxes.dtype), coef], -1)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
