"""3D keypoints of each instance's box: where its image features are sampled [SparseBox3DKeyPointsGenerator].

7 fixed points (the centre and +-0.45 * size along each box axis) plus a few learnable ones predicted from
the instance feature, `(sigmoid(Linear(feature)) - 0.5) * size`. All are rotated by the box yaw and moved to
its centre. The segmenter filter (method.md section 2) projects exactly these points into the cameras, so
the model returns the last layer's keypoints with every detection.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .box import COS_YAW, SIN_YAW, X, Z, box_sizes_lwh
from .config import ModelConfig


class KeypointsGenerator(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        s = cfg.fixed_point_scale
        fixed = torch.tensor([[0, 0, 0], [s, 0, 0], [-s, 0, 0], [0, s, 0], [0, -s, 0], [0, 0, s], [0, 0, -s]],
                             dtype=torch.float32)  # (7, 3) in box units: (along heading, across, up)
        self.register_buffer("fixed", fixed, persistent=False)
        self.num_learnable = cfg.num_learnable_points
        self.learnable = nn.Linear(cfg.embed_dim, self.num_learnable * 3) if self.num_learnable else None

    def forward(self, box: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        """box (B, N, 11), feature (B, N, D) -> keypoints (B, N, P, 3) in the ego frame."""
        b, n, _ = box.shape
        size = box_sizes_lwh(box)  # (B, N, 3) as (l, w, h), matching the fixed points' axes
        scale = self.fixed.expand(b, n, -1, -1)  # (B, N, 7, 3)
        if self.learnable is not None:
            learned = self.learnable(feature).sigmoid().sub(0.5).reshape(b, n, self.num_learnable, 3)  # (B, N, P_l, 3)
            scale = torch.cat([scale, learned], dim=2)  # (B, N, P, 3)
        local = scale * size[:, :, None, :]  # (B, N, P, 3) metres in the box frame
        norm = torch.hypot(box[..., SIN_YAW], box[..., COS_YAW]).clamp(min=1e-6)[..., None]  # (B, N, 1)
        sin, cos = box[..., SIN_YAW, None] / norm, box[..., COS_YAW, None] / norm  # (B, N, 1) each
        x = cos * local[..., 0] - sin * local[..., 1]
        y = sin * local[..., 0] + cos * local[..., 1]
        rotated = torch.stack([x, y, local[..., 2]], dim=-1)  # (B, N, P, 3)
        return rotated + box[:, :, None, X:Z + 1]
