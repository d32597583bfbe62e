"""Dense auxiliary supervision of the image features (training only; inference never runs it).

The sparse head supervises the encoder through ~20 matched queries per frame, which is slow to teach a
CNN trained from scratch what a car looks like and how far it is. SparseDrive adds a dense depth branch
supervised by LiDAR; we have 3D boxes, so the dense targets come from them: per camera and FPN level
(strides 4 and 8), a class-agnostic heatmap with a Gaussian at each labelled box's projected centre
(CenterNet-style focal loss) and the log-depth of that centre at its peak cell (L1). Labels of weight 0
(unconfirmed pseudo-labels, invisible objects) draw no peak and mask their surroundings out of the loss.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from .box import W, X, Z
from .config import ModelConfig

DENSE_LEVELS = 2  # the two finest FPN levels
MIN_DEPTH_M = 0.5
W_HEAT = 1.0
W_DEPTH = 1.0


class DenseHead(nn.Module):
    """One small conv head shared by the levels: heatmap logit and log-depth per cell."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c = cfg.fpn_channels
        self.net = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, 2, 1))
        with torch.no_grad():
            self.net[-1].bias.copy_(torch.tensor([-4.595, math.log(20.0)]))  # heat prior 0.01; depth 20 m

    def forward(self, maps: list[torch.Tensor]) -> list[torch.Tensor]:
        """[(B*N_cam, F, H_l, W_l)] -> [(B*N_cam, 2, H_l, W_l)]: channel 0 heat logit, 1 log-depth."""
        return [self.net(m) for m in maps[:DENSE_LEVELS]]


def _level_targets(centres: torch.Tensor, radius_m: torch.Tensor, weights: torch.Tensor, lidar2img: torch.Tensor,
                   hw: tuple[int, int], stride: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One batch element, one level. centres (M, 3), radius_m (M,), weights (M,), lidar2img (C, 4, 4) ->
    heat (C, h, w) in [0, 1], peak mask (C, h, w), depth target (C, h, w), ignore mask (C, h, w)."""
    c = lidar2img.shape[0]
    h, w = hw
    dev = centres.device
    heat = torch.zeros(c, h * w, device=dev)
    peak = torch.zeros(c, h * w, dtype=torch.bool, device=dev)
    depth = torch.zeros(c, h * w, device=dev)
    ignore = torch.zeros(c, h * w, dtype=torch.bool, device=dev)
    if len(centres):
        homo = torch.cat([centres, centres.new_ones(len(centres), 1)], dim=1)  # (M, 4)
        cam = torch.einsum("cij,mj->cmi", lidar2img.float(), homo)  # (C, M, 4)
        d = cam[..., 2]
        # pixel u (centres at integers) -> cell coordinate (centres at integers) of a stride-s map
        u = (cam[..., 0] / d.clamp(min=1e-3) + 0.5) / stride - 0.5  # (C, M)
        v = (cam[..., 1] / d.clamp(min=1e-3) + 0.5) / stride - 0.5
        focal = lidar2img[:, 0, 0].float()[:, None] / stride  # (C, 1) cells per metre at depth 1 (approx.)
        sigma = (focal * radius_m[None] / d.clamp(min=1e-3) / 3).clamp(min=0.5)  # (C, M)
        inside = (d > MIN_DEPTH_M) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32, device=dev),
                                torch.arange(w, dtype=torch.float32, device=dev), indexing="ij")
        du = xs.flatten()[None, None] - u[..., None]  # (C, M, h*w)
        dv = ys.flatten()[None, None] - v[..., None]
        g = torch.exp(-(du ** 2 + dv ** 2) / (2 * sigma[..., None] ** 2)) * inside[..., None]  # (C, M, h*w)
        positive = weights > 0
        heat = (g * positive[None, :, None]).amax(dim=1) if positive.any() else heat
        ignore = (g * (~positive)[None, :, None]).amax(dim=1) > 0.1 if (~positive).any() else ignore
        cell = (v.round().clamp(0, h - 1) * w + u.round().clamp(0, w - 1)).long()  # (C, M)
        ok = inside & positive[None]
        for ci in range(c):
            idx = cell[ci][ok[ci]]
            peak[ci, idx] = True
            depth[ci, idx] = d[ci][ok[ci]].log()
            heat[ci, idx] = 1.0
    return heat.view(c, h, w), peak.view(c, h, w), depth.view(c, h, w), (ignore & ~peak).view(c, h, w)


def dense_loss(outputs: list[torch.Tensor], boxes: list[torch.Tensor], weights: list[torch.Tensor],
               lidar2img: torch.Tensor, image_hw: tuple[int, int], denom: float) -> dict[str, torch.Tensor]:
    """Focal heatmap loss (CenterNet: alpha 2, beta 4) + L1 log-depth at peaks, over levels and cameras.

    outputs: DenseHead's per level (B*C, 2, h, w); boxes/weights per batch element (M, 11) / (M,);
    lidar2img (B, C, 4, 4) in input pixels; denom: the batch's label weight (shared by micro-batches)."""
    b, c = lidar2img.shape[:2]
    total = {"dense_heat": outputs[0].new_zeros(()), "dense_depth": outputs[0].new_zeros(())}
    for out in outputs:
        h, w = out.shape[-2:]
        stride = image_hw[0] / h
        pred = out.view(b, c, 2, h, w)
        for i in range(b):
            centres = boxes[i][:, X:Z + 1].float()
            radius = boxes[i][:, W].exp().float()  # half-ish extent: the width, in metres
            heat, peak, depth, ignore = _level_targets(centres, radius, weights[i], lidar2img[i], (h, w), stride)
            logit = pred[i, :, 0]  # (C, h, w)
            p = logit.sigmoid().clamp(1e-4, 1 - 1e-4)
            pos_loss = -((1 - p) ** 2) * torch.log(p) * peak
            neg_loss = -((1 - heat) ** 4) * (p ** 2) * torch.log(1 - p) * (~peak & ~ignore)
            total["dense_heat"] = total["dense_heat"] + (pos_loss.sum() + neg_loss.sum()) / max(denom, 1.0)
            if peak.any():
                err = (pred[i, :, 1][peak] - depth[peak]).abs()
                total["dense_depth"] = total["dense_depth"] + err.sum() / max(denom, 1.0)
    return total
