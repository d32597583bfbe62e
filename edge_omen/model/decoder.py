"""One decoder layer of the sparse detector, and the refinement / classification / quality heads it ends in.

Order of operations [Sparse4Dv3]:
    temporal cross-attention to carried instances -> self-attention -> norm ->
    deformable aggregation -> FFN -> norm -> refine (box, classes, quality).
The first layer is single-frame: it has no attention and starts at the deformable aggregation.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .aggregation import DeformableAggregation
from .box import BOX_DIM, COS_YAW, H, SIN_YAW, VX, X
from .config import ModelConfig

PRIOR_LOGIT = -4.595  # logit of 0.01: a new classifier row starts at "almost surely not this class"
QUALITY_DIM = 2  # centerness, yawness
CNS, YNS = 0, 1


def mlp(d: int, out: int, depth: int = 2) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(depth):
        layers += [nn.Linear(d, d), nn.ReLU(inplace=True), nn.LayerNorm(d)]
    return nn.Sequential(*layers, nn.Linear(d, out))


class FFN(nn.Module):
    def __init__(self, d: int, ratio: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d, d * ratio), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(d * ratio, d), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class RefineHead(nn.Module):
    """Box deltas, per-class logits and quality logits from an instance [SparseBox3DRefinementModule].

    x, y, z and log sizes are refined (anchor + delta); sin/cos yaw are predicted directly; velocity is the
    predicted translation over the frame interval plus the anchor's velocity.
    """

    def __init__(self, cfg: ModelConfig, num_classes: int) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.reg = mlp(d, BOX_DIM)
        self.cls = mlp(d, num_classes)
        self.quality = mlp(d, QUALITY_DIM)
        nn.init.constant_(self.cls[-1].bias, PRIOR_LOGIT)

    def forward(self, feature: torch.Tensor, anchor: torch.Tensor, anchor_embed: torch.Tensor,
                dt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """feature, anchor_embed (B, N, D), anchor (B, N, 11), dt (B,) -> box (B, N, 11), cls (B, N, C), quality (B, N, 2)."""
        pos = feature + anchor_embed
        delta = self.reg(pos)  # (B, N, 11)
        box = torch.cat([
            anchor[..., X:H + 1] + delta[..., X:H + 1],
            delta[..., SIN_YAW:COS_YAW + 1],
            delta[..., VX:] / dt[:, None, None].to(delta.dtype) + anchor[..., VX:],
        ], dim=-1)
        return box, self.cls(feature), self.quality(pos)


class DecoderLayer(nn.Module):
    def __init__(self, cfg: ModelConfig, num_classes: int, temporal: bool) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.temporal = temporal
        if temporal:
            self.temporal_attn = nn.MultiheadAttention(d, cfg.num_heads, dropout=cfg.dropout, batch_first=True)
            self.self_attn = nn.MultiheadAttention(d, cfg.num_heads, dropout=cfg.dropout, batch_first=True)
            self.norm_attn = nn.LayerNorm(d)
        self.aggregation = DeformableAggregation(cfg)
        self.ffn = FFN(d, cfg.ffn_ratio, cfg.dropout)
        self.norm_ffn = nn.LayerNorm(d)
        self.refine = RefineHead(cfg, num_classes)

    def forward(self, feature: torch.Tensor, anchor: torch.Tensor, anchor_embed: torch.Tensor,
                temp_feature: torch.Tensor | None, temp_embed: torch.Tensor | None, temp_valid: torch.Tensor | None,
                strips: list[torch.Tensor], lidar2img: torch.Tensor, image_hw: tuple[int, int],
                dt: torch.Tensor, attn_mask: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One layer. temp_* are the carried instances (B, N_t, D) and which batch elements have them (B,);
        attn_mask (N, N) bool, True = may not attend (denoising queries)."""
        if self.temporal:
            if temp_feature is not None:
                q = feature + anchor_embed
                attn, _ = self.temporal_attn(q, temp_feature + temp_embed, temp_feature, need_weights=False)
                feature = feature + attn * temp_valid[:, None, None].to(attn.dtype)  # reset elements: no-op
            q = feature + anchor_embed
            attn, _ = self.self_attn(q, q, feature, attn_mask=attn_mask, need_weights=False)
            feature = self.norm_attn(feature + attn)
        feature = self.aggregation(feature, anchor, anchor_embed, strips, lidar2img, image_hw)
        feature = self.norm_ffn(self.ffn(feature))
        box, cls, quality = self.refine(feature, anchor, anchor_embed, dt)
        return feature, box, cls, quality
