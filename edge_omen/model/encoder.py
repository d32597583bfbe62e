"""Image encoder: a small plain CNN (5 stages, stride 2 each) and an FPN over three of its stages.

Every camera image goes through the same weights; the output is one feature map per FPN level, each
(B * num_cams, C, H / stride, W / stride). GroupNorm instead of BatchNorm keeps a sample's features
independent of the rest of the batch, so gradient accumulation and data-parallel training give exactly
the gradients of the full batch.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import ModelConfig


def _conv(c_in: int, c_out: int, stride: int, groups: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(min(groups, c_out), c_out),
        nn.ReLU(inplace=True),
    )


class Stage(nn.Module):
    """Downsample by 2, then one more 3x3 conv with a residual connection."""

    def __init__(self, c_in: int, c_out: int, groups: int) -> None:
        super().__init__()
        self.down = _conv(c_in, c_out, 2, groups)
        self.conv = nn.Sequential(
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            nn.GroupNorm(min(groups, c_out), c_out),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.down(x)
        return F.relu(x + self.conv(x), inplace=True)


class ImageEncoder(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        chans = (3, *cfg.encoder_channels)
        self.stages = nn.ModuleList(Stage(chans[i], chans[i + 1], cfg.norm_groups) for i in range(len(chans) - 1))
        self.levels = cfg.fpn_levels
        c = cfg.fpn_channels
        # FPN: 1x1 lateral convs from every used stage, plus the top stage folded into the coarsest level
        self.top = nn.Conv2d(chans[-1], c, 1)
        self.lateral = nn.ModuleList(nn.Conv2d(chans[i + 1], c, 1) for i in self.levels)
        self.output = nn.ModuleList(nn.Conv2d(c, c, 3, padding=1) for _ in self.levels)
        # images arrive as uint8 BGR; this is the only normalisation
        self.register_buffer("mean", torch.tensor([0.45, 0.45, 0.45]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """images (B, N_cam, 3, H, W) uint8 or float in [0, 255] -> list of (B * N_cam, C, H_l, W_l)."""
        b, n, _, h, w = images.shape
        x = images.reshape(b * n, 3, h, w).float().div(255.0)  # (B*N_cam, 3, H, W)
        x = (x - self.mean) / self.std
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        out: list[torch.Tensor] = [None] * len(self.levels)  # type: ignore[list-item]
        prev = self.top(feats[-1])
        for j in reversed(range(len(self.levels))):  # coarse to fine
            lat = self.lateral[j](feats[self.levels[j]])
            prev = lat + F.interpolate(prev, size=lat.shape[-2:], mode="nearest")
            out[j] = self.output[j](prev)
        return out
