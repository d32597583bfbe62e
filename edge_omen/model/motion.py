"""The motion head: K future trajectories per agent, with mode scores [SparseDrive MotionPlanningHead].

For every detector instance (slot) of the current frame:
  1. interaction blocks, each: attention over the agent's own history (its features in earlier frames,
     which ride with its carried slot, plus its current feature so no agent has an empty key set) ->
     norm -> agent-agent attention to the top-M agents by score -> norm -> FFN -> norm.
  2. the **motion query** of the agent is `instance_feature + anchor_embedding` after those blocks: the one
     per-agent D-dim latent that enters mode expansion (SparseDrive has no separate tensor for it; this is our
     definition, and what replay selection reads, method.md section 3).
  3. mode expansion: the agent's class picks K motion anchors (agent frame, per class, k-means), rotated by
     the detected yaw into the ego frame; the sine embedding of each anchor's end point is the mode query,
     added to the motion query -> (B, N, K, D); with `mode_context_points`, plus the image features along
     each anchor's path (mode_context.py: our addition, SparseDrive attends to map instances instead);
     with `map_context_points`, plus where the recorded map's lanes are along it (map_context.py).
  4. per mode: one logit, and T x 2 step offsets (ego frame) whose cumulative sum is added to the rotated
     anchor (our choice: residual to the anchor, so modes specialise from the first step) -> positions
     relative to the agent's centre. Absolute positions = box centre + these.
An ego query for planning (paper section III-D) would be one more row in the agent set; not built.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from .box import COS_YAW, SIN_YAW
from .config import ModelConfig
from .decoder import FFN, mlp
from .map_context import MapContext
from .mode_context import ModeContext


def sine_embedding(xy: torch.Tensor, dim: int, scale: float = 2 * math.pi, temperature: float = 10000.0
                   ) -> torch.Tensor:
    """(..., 2) positions (roughly in [-1, 1]) -> (..., dim) sine/cosine features [DAB-DETR]."""
    half = dim // 2
    freq = temperature ** (2 * (torch.arange(half // 2, dtype=xy.dtype, device=xy.device) / half))  # (dim/4,)
    parts = []
    for c in range(2):
        a = xy[..., c:c + 1] * scale / freq  # (..., dim/4)
        parts += [a.sin(), a.cos()]
    return torch.cat(parts, dim=-1)  # (..., dim)


def rotate_xy(xy: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
    """Rotate (B, N, ..., 2) by per-agent angles given as sin, cos (B, N)."""
    extra = (1,) * (xy.dim() - 3)
    s, c = sin.view(*sin.shape, *extra), cos.view(*cos.shape, *extra)
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], dim=-1)


class MotionBlock(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.history_attn = nn.MultiheadAttention(d, cfg.num_heads, dropout=cfg.dropout, batch_first=True)
        self.agent_attn = nn.MultiheadAttention(d, cfg.num_heads, dropout=cfg.dropout, batch_first=True)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.ffn = FFN(d, cfg.ffn_ratio, cfg.dropout)

    def forward(self, feature: torch.Tensor, embed: torch.Tensor, hist_feature: torch.Tensor,
                hist_embed: torch.Tensor, hist_valid: torch.Tensor, top_idx: torch.Tensor) -> torch.Tensor:
        b, n, d = feature.shape
        h = hist_feature.shape[2]
        # the agent's own history: one query per agent, keys = [now, earlier frames]
        q = (feature + embed).reshape(b * n, 1, d)  # (B*N, 1, D)
        keys = torch.cat([(feature + embed)[:, :, None], hist_feature + hist_embed], dim=2)  # (B, N, 1+H, D)
        values = torch.cat([feature[:, :, None], hist_feature], dim=2)  # (B, N, 1+H, D)
        pad = ~torch.cat([hist_valid.new_ones(b, n, 1), hist_valid], dim=2)  # (B, N, 1+H)
        attn, _ = self.history_attn(q, keys.reshape(b * n, 1 + h, d), values.reshape(b * n, 1 + h, d),
                                    key_padding_mask=pad.reshape(b * n, 1 + h), need_weights=False)
        feature = self.norm1(feature + attn.reshape(b, n, d))  # (B, N, D)
        # agent-agent: every agent attends to the M most confident ones
        gather = top_idx[..., None].expand(-1, -1, d)  # (B, M, D)
        key_feature = feature.gather(1, gather)
        key_embed = embed.gather(1, gather)
        attn, _ = self.agent_attn(feature + embed, key_feature + key_embed, key_feature, need_weights=False)
        feature = self.norm2(feature + attn)
        return self.norm3(self.ffn(feature))


class MotionHead(nn.Module):
    def __init__(self, cfg: ModelConfig, motion_anchors: torch.Tensor) -> None:
        super().__init__()
        d, k, t = cfg.embed_dim, cfg.num_modes, cfg.future_steps
        if motion_anchors.dim() != 4 or motion_anchors.shape[1:] != (k, t, 2):
            raise ValueError(f"motion anchors must be (classes, {k}, {t}, 2), got {tuple(motion_anchors.shape)}")
        self.cfg = cfg
        self.register_buffer("anchors", motion_anchors.clone().float())  # (C, K, T, 2) agent frame, metres
        self.blocks = nn.ModuleList(MotionBlock(cfg) for _ in range(cfg.motion_layers))
        self.mode_encoder = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.context = ModeContext(cfg) if cfg.mode_context_points else None
        self.map_context = MapContext(cfg) if cfg.map_context_points else None
        self.cls = mlp(d, 1)
        self.reg = mlp(d, t * 2)
        nn.init.zeros_(self.reg[-1].weight)  # start at the anchors
        nn.init.zeros_(self.reg[-1].bias)

    def forward(self, feature: torch.Tensor, embed: torch.Tensor, box: torch.Tensor, score: torch.Tensor,
                cls: torch.Tensor, hist_feature: torch.Tensor, hist_embed: torch.Tensor, hist_valid: torch.Tensor,
                strips: list[torch.Tensor] | None = None, lidar2img: torch.Tensor | None = None,
                image_hw: tuple[int, int] = (0, 0), map_points: torch.Tensor | None = None,
                map_valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> mode logits (B, N, K), positions relative to the box centre (B, N, K, T, 2), motion query (B, N, D).

        feature/embed (B, N, D): final detector features and anchor embeddings; box (B, N, 11) the final
        boxes; score (B, N) detection scores; cls (B, N, C) class logits; hist_* from the instance bank;
        map_points (B, Q, 5) / map_valid (B, Q): the map in the ego frame (sequence/map_points.py), None without one.
        """
        b, n, d = feature.shape
        k, t = self.cfg.num_modes, self.cfg.future_steps
        top_idx = score.detach().topk(min(self.cfg.motion_interaction_agents, n), dim=1).indices  # (B, M)
        for block in self.blocks:
            feature = block(feature, embed, hist_feature, hist_embed, hist_valid, top_idx)
        motion_query = feature + embed  # (B, N, D): THE motion query (see module docstring)

        box = box.detach()
        norm = torch.hypot(box[..., SIN_YAW], box[..., COS_YAW]).clamp(min=1e-6)
        sin, cos = box[..., SIN_YAW] / norm, box[..., COS_YAW] / norm  # (B, N)
        anchors = self.anchors[cls.detach().argmax(dim=-1)]  # (B, N, K, T, 2) agent frame
        anchors = rotate_xy(anchors, sin, cos)  # (B, N, K, T, 2) ego frame
        mode_query = self.mode_encoder(sine_embedding(anchors[..., -1, :] / self.cfg.max_range_m, d))  # (B, N, K, D)
        query = motion_query[:, :, None, :] + mode_query  # (B, N, K, D)
        if self.context is not None:
            if strips is None or lidar2img is None:
                raise ValueError("this motion head samples image features along its modes: pass strips and lidar2img")
            query = query + self.context(anchors, box, strips, lidar2img, image_hw)
        if self.map_context is not None:
            query = query + self.map_context(anchors, box, sin, cos, map_points, map_valid)
        logits = self.cls(query).squeeze(-1)  # (B, N, K)
        steps = self.reg(query).reshape(b, n, k, t, 2)  # (B, N, K, T, 2)
        positions = anchors + steps.cumsum(dim=3)
        return logits, positions, motion_query
