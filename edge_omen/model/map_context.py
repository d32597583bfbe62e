"""Map context for each forecast mode: where the nearest lane and walkway are along the mode's anchor path.

What a car will do over 6 s (follow a bend, turn into a junction's exit, change lanes) is written in
the road, and the motion head sees the road only through other agents (docs/model.md, "What limits
mAP_f"). SparseDrive gives its motion head map instances from an online mapping head; with a map
recorded in the sequence (`/map`, format 1.1) this model reads it directly. Per agent and mode, at S
points of the mode's anchor path (evenly spaced, the last one its end; path_steps): for lanes and for
walkways each, the offset to the nearest map point and that point's direction, both in the agent's frame
(x along its heading), its distance, and whether there is one within range -> an MLP to D, added to the
mode query. So a mode whose anchor turns left learns whether a lane goes left there, and by how much its
path should bend to meet it. The MLP's last layer starts at 0: a head given this part forecasts exactly
as before until it is trained (stage 3 on a shipped model). Without a map (recorded drives), every
point reads "no lane within range".
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .box import X, Y
from .config import ModelConfig
from .mode_context import path_steps

REACH_M = 10.0  # offsets are scaled by this, and a map point further than it counts as none
KINDS = 2  # lanes, walkways
PER_KIND = 6  # offset (2), tangent (2), distance, present


class MapContext(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.steps = path_steps(cfg.future_steps, cfg.map_context_points)
        d = cfg.embed_dim
        self.mlp = nn.Sequential(nn.Linear(len(self.steps) * KINDS * PER_KIND, d), nn.ReLU(inplace=True),
                                 nn.Linear(d, d))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, paths: torch.Tensor, box: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor,
                map_points: torch.Tensor | None, map_valid: torch.Tensor | None) -> torch.Tensor:
        """paths (B, N, K, T, 2) relative to the box centre, ego frame; box (B, N, 11); sin, cos (B, N) of the
        heading; map_points (B, Q, 5) ego frame with map_valid (B, Q) (None: no map) -> (B, N, K, D)."""
        b, n, k = paths.shape[:3]
        return self.mlp(self.features(paths, box, sin, cos, map_points, map_valid).reshape(b, n, k, -1))

    @torch.no_grad()
    def features(self, paths: torch.Tensor, box: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor,
                 map_points: torch.Tensor | None, map_valid: torch.Tensor | None) -> torch.Tensor:
        """-> (B, N, K, S, KINDS, PER_KIND): what the MLP reads (no gradient: it is geometry of fixed inputs)."""
        b, n, k = paths.shape[:3]
        s = len(self.steps)
        at = paths[:, :, :, self.steps] + box[:, :, None, None, X:Y + 1]  # (B, N, K, S, 2) ego frame
        out = at.new_zeros(b, n, k, s, KINDS, PER_KIND)
        if map_points is None or map_points.shape[1] == 0:
            return out
        flat = at.reshape(b, n * k * s, 2)  # (B, M, 2)
        dist = torch.cdist(flat, map_points[..., :2].to(flat.dtype))  # (B, M, Q)
        sn, cs = sin[:, :, None, None], cos[:, :, None, None]  # into the agent's frame: rotate by -heading
        local = lambda v: torch.stack([cs * v[..., 0] + sn * v[..., 1], -sn * v[..., 0] + cs * v[..., 1]], -1)  # noqa: E731
        for kind in range(KINDS):
            usable = map_valid & ((map_points[..., 4] > 0.5) == bool(kind))  # (B, Q)
            penalty = dist.new_zeros(usable.shape).masked_fill_(~usable, float("inf"))
            near, idx = (dist + penalty[:, None, :]).min(dim=-1)  # (B, M): one pass, not a masked copy
            hit = map_points.gather(1, idx[..., None].expand(-1, -1, 5)).to(flat.dtype)  # (B, M, 5)
            present = (near <= REACH_M).view(b, n, k, s, 1)
            offset = (hit[..., :2] - flat).view(b, n, k, s, 2)
            tangent = hit[..., 2:4].view(b, n, k, s, 2)
            feat = torch.cat([local(offset) / REACH_M, local(tangent), near.view(b, n, k, s, 1) / REACH_M,
                              present.to(flat.dtype)], dim=-1)  # (B, N, K, S, 6)
            out[:, :, :, :, kind] = torch.where(present, feat, 0.0)  # inf * 0 would be NaN
        return out
