"""Scene context for each forecast mode: image features sampled along the mode's anchor path.

The motion head sees the road and the traffic only through other agents' queries, so it forecasts about
as well as a perfect constant velocity would (docs/model.md, "What limits mAP_f"). Whether a car will turn
at a junction, stop behind a queue or go on straight is written in the images around where each mode
would take it. Per agent and mode: S points of the mode's anchor path (evenly spaced, the last one its
end), at the box centre's height, projected into every camera -> the FPN levels sampled there (bilinear,
a plain mean over the cameras that see the point and over the levels) -> with one visibility flag per
point -> Linear to D, added to the mode query. The projection's weights start at 0, so a head given this
part outputs exactly what it did without it until it is trained (stage 3 on a shipped model). Measured on
the shipped model it adds nothing (docs/model.md, "Image features along each mode"), so it is off by
default; it stays for encoders trained to keep the road in their features.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .aggregation import project_points, seeing_cameras, strip_grid
from .box import X, Z
from .config import ModelConfig


def path_steps(future_steps: int, points: int) -> list[int]:
    """The S step indices sampled along a T-step path: evenly spaced, the last step always among them."""
    return sorted({round((i + 1) * future_steps / points) - 1 for i in range(points)})


class ModeContext(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.steps = path_steps(cfg.future_steps, cfg.mode_context_points)
        s, f = len(self.steps), cfg.fpn_channels
        self.norm = nn.LayerNorm(s * f)
        self.proj = nn.Linear(s * f + s, cfg.embed_dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, paths: torch.Tensor, box: torch.Tensor, strips: list[torch.Tensor], lidar2img: torch.Tensor,
                image_hw: tuple[int, int]) -> torch.Tensor:
        """paths (B, N, K, T, 2) relative to the box centre, ego frame; box (B, N, 11) -> (B, N, K, D)."""
        features, seen = self.sample(paths, box, strips, lidar2img, image_hw)  # (B, N, K, S, F), (B, N, K, S)
        b, n, k = seen.shape[:3]
        return self.proj(torch.cat([self.norm(features.reshape(b, n, k, -1)), seen.to(features.dtype)], dim=-1))

    def sample(self, paths: torch.Tensor, box: torch.Tensor, strips: list[torch.Tensor], lidar2img: torch.Tensor,
               image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> the mean feature at each path point (B, N, K, S, F), 0 where no camera sees it; and whether one
        does (B, N, K, S) bool."""
        b, n, k, _, _ = paths.shape
        s, n_cam = len(self.steps), lidar2img.shape[1]
        xy = paths[:, :, :, self.steps] + box[:, :, None, None, X:Z]  # (B, N, K, S, 2) ego frame
        z = box[:, :, None, None, Z:Z + 1].expand(-1, -1, k, s, -1)
        points = torch.cat([xy, z], dim=-1).reshape(b, n * k, s, 3)  # (B, N*K, S, 3)
        grid, visible = project_points(points, lidar2img, image_hw)  # (B, C, N*K, S, 2), (B, C, N*K, S)
        cams = seeing_cameras(visible)  # (B, V, N*K, S)
        v = cams.shape[1]
        seen = torch.gather(visible, 1, cams).to(points.dtype)  # (B, V, N*K, S): 1 where camera V sees the point
        count = seen.sum(dim=1)  # (B, N*K, S)
        weight = (seen / count.clamp(min=1)[:, None]).permute(0, 2, 1, 3).reshape(b, 1, n * k, v * s)
        cam_xy = torch.gather(grid, 1, cams[..., None].expand(-1, -1, -1, -1, 2))  # (B, V, N*K, S, 2)
        out = points.new_zeros(b, strips[0].shape[1], n * k, s)
        for strip in strips:
            sampled = F.grid_sample(strip, strip_grid(cam_xy, cams, strip.shape[-1], n_cam), mode="bilinear",
                                    padding_mode="zeros", align_corners=False)  # (B, F, N*K, V*S)
            out = out + (sampled * weight).view(b, -1, n * k, v, s).sum(dim=3)  # (B, F, N*K, S)
        out = out.permute(0, 2, 3, 1).reshape(b, n, k, s, -1) / len(strips)  # (B, N, K, S, F)
        return out, (count > 0).view(b, n, k, s)
