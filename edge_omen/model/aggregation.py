"""Multi-view deformable aggregation: sample image features at each instance's keypoints in every camera.

Per instance: keypoints (keypoints.py) -> project into every camera with its lidar2img (ego -> pixels
times depth) -> divide by depth (clamped at 1e-5) -> normalise to [-1, 1] -> `grid_sample` each FPN
level (bilinear, zero padding, align_corners=False) -> weight with a softmax over cameras x levels x points
(per channel group) predicted from `feature + anchor embedding + camera embedding` -> sum -> project ->
add to the feature [DeformableFeatureAggregation, without its CUDA op]. Points behind a camera get weight
0: the softmax runs over the visible samples only (in front and inside the image). So only the cameras
that see a keypoint are sampled (seeing_cameras), in one grid_sample per level over the cameras laid side
by side (camera_strips): the all-camera result from about a third of the samples. The levels are sampled one
at a time so the working memory stays at one level's samples.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import ModelConfig
from .keypoints import KeypointsGenerator

MIN_DEPTH = 1e-5


def project_points(points: torch.Tensor, lidar2img: torch.Tensor, image_hw: tuple[int, int]
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego points (B, N, P, 3), lidar2img (B, C, 4, 4) -> grid (B, C, N, P, 2) in [-1, 1], visible (B, C, N, P).

    visible: in front of the camera and inside its image. lidar2img maps to OpenCV pixel coordinates
    (pixel centres at integers); grid_sample with align_corners=False puts pixel centres at
    (i + 0.5) / size, hence the half-pixel shift.
    """
    h, w = image_hw
    ones = torch.ones_like(points[..., :1])
    homo = torch.cat([points, ones], dim=-1)  # (B, N, P, 4)
    cam = torch.einsum("bcij,bnpj->bcnpi", lidar2img.to(points.dtype), homo)  # (B, C, N, P, 4)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp(min=MIN_DEPTH)[..., None]  # (B, C, N, P, 2) pixels
    size = points.new_tensor([w, h])
    grid = (uv + 0.5) / size * 2.0 - 1.0
    visible = (depth > MIN_DEPTH) & (grid.abs() <= 1.0).all(dim=-1)
    return grid, visible


def camera_features(lidar2img: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """(B, C, 4, 4) -> (B, C, 12): the projection scaled to image units, a camera's identity for its embedding."""
    h, w = image_hw
    scale = lidar2img.new_tensor([1.0 / w, 1.0 / h, 1.0]).view(1, 1, 3, 1)
    return (lidar2img[:, :, :3, :] * scale).flatten(2)  # (B, C, 12)


class DeformableAggregation(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d, c = cfg.embed_dim, cfg.fpn_channels
        self.num_levels = len(cfg.fpn_levels)
        self.num_points = cfg.num_points
        self.num_groups = cfg.num_groups
        self.keypoints = KeypointsGenerator(cfg)
        self.camera_encoder = nn.Sequential(nn.Linear(12, d), nn.ReLU(inplace=True), nn.LayerNorm(d),
                                            nn.Linear(d, d), nn.ReLU(inplace=True), nn.LayerNorm(d))
        self.weights_fc = nn.Linear(d, self.num_levels * self.num_points * self.num_groups)
        self.output_proj = nn.Linear(c, d)
        self.drop = nn.Dropout(cfg.dropout)
        nn.init.zeros_(self.weights_fc.weight)  # start from uniform weights
        nn.init.zeros_(self.weights_fc.bias)

    def sample_weights(self, feature: torch.Tensor, anchor_embed: torch.Tensor, visible: torch.Tensor,
                       lidar2img: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
        """The weight of every sample, (B, N, C, L, P, G): a softmax per group over the visible ones, 0 elsewhere."""
        b, n, _ = feature.shape
        n_cam = lidar2img.shape[1]
        cam_embed = self.camera_encoder(camera_features(lidar2img, image_hw))  # (B, C, D)
        query = (feature + anchor_embed)[:, :, None, :] + cam_embed[:, None, :, :]  # (B, N, C, D)
        logits = self.weights_fc(query)  # (B, N, C, L*P*G)
        logits = logits.reshape(b, n, n_cam, self.num_levels, self.num_points, self.num_groups)
        # the softmax runs over the samples that can see something: a point behind a camera or outside its
        # image gets weight 0 (an instance seen by one camera is not diluted by the five that cannot see it)
        mask = visible.permute(0, 2, 1, 3)[:, :, :, None, :, None]  # (B, N, C, 1, P, 1)
        seen = mask.flatten(2).any(dim=2).view(b, n, 1, 1, 1, 1)  # (B, N, 1, 1, 1, 1): any camera at all
        logits = logits.masked_fill(~mask & seen, float("-inf"))  # (an instance nobody sees keeps finite logits)
        logits = logits.reshape(b, n, n_cam * self.num_levels * self.num_points, self.num_groups)
        weights = logits.softmax(dim=2).reshape(b, n, n_cam, self.num_levels, self.num_points, self.num_groups)
        weights = weights * mask.to(weights.dtype)  # ... and then weight 0 everywhere
        return weights

    def forward(self, feature: torch.Tensor, box: torch.Tensor, anchor_embed: torch.Tensor,
                strips: list[torch.Tensor], lidar2img: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
        """feature/anchor_embed (B, N, D), box (B, N, 11), strips [(B, F, H_l, C*(W_l+1))] (camera_strips),
        lidar2img (B, C, 4, 4)."""
        b, n, _ = feature.shape
        n_cam = lidar2img.shape[1]
        points = self.keypoints(box, feature)  # (B, N, P, 3)
        grid, visible = project_points(points, lidar2img, image_hw)  # (B, C, N, P, 2), (B, C, N, P)
        weights = self.sample_weights(feature, anchor_embed, visible, lidar2img, image_hw)  # (B, N, C, L, P, G)
        cams = seeing_cameras(visible)  # (B, K, N, P)
        k, lv, p, g = cams.shape[1], self.num_levels, self.num_points, self.num_groups
        w = torch.gather(weights, 2, cams.permute(0, 2, 1, 3)[:, :, :, None, :, None].expand(-1, -1, -1, lv, -1, g))
        w = w.permute(0, 3, 5, 1, 2, 4).reshape(b, lv, g, 1, n, k * p)  # (B, L, G, 1, N, K*P)
        xy = torch.gather(grid, 1, cams[..., None].expand(-1, -1, -1, -1, 2))  # (B, K, N, P, 2)
        out = feature.new_zeros(b, g, strips[0].shape[1] // g, n)
        for level, strip in enumerate(strips):  # one level at a time: bounded working memory
            f = strip.shape[1]
            sampled = F.grid_sample(strip, strip_grid(xy, cams, strip.shape[-1], n_cam), mode="bilinear",
                                    padding_mode="zeros", align_corners=False)  # (B, F, N, K*P)
            out = out + (sampled.view(b, g, f // g, n, k * p) * w[:, level]).sum(dim=-1)  # (B, G, F/G, N)
        out = self.output_proj(out.permute(0, 3, 1, 2).reshape(b, n, -1))  # (B, N, D)
        return feature + self.drop(out)


def camera_strips(feature_maps: list[torch.Tensor], n_cam: int) -> list[torch.Tensor]:
    """[(B*C, F, H, W)] -> [(B, F, H, C*(W+1))]: each level's cameras side by side, one zero column after
    each, so that one grid_sample per level reaches every camera and a sample at a camera's edge blends
    with zeros, as grid_sample's zero padding of that camera alone would. Made once per keyframe."""
    strips = []
    for fmap in feature_maps:
        bc, f, h, w = fmap.shape
        strip = fmap.new_zeros(bc // n_cam, f, h, n_cam, w + 1)
        strip[..., :w] = fmap.view(bc // n_cam, n_cam, f, h, w).permute(0, 2, 3, 1, 4)
        strips.append(strip.view(bc // n_cam, f, h, n_cam * (w + 1)))
    return strips


def seeing_cameras(visible: torch.Tensor) -> torch.Tensor:
    """visible (B, C, N, P) -> the K cameras to sample per keypoint (B, K, N, P), its visible ones first.

    K is the most cameras any keypoint is visible in (1 or 2 on a surround rig, never more than C), so the
    K taken hold every weight that is not 0 and their sum is the one over all C cameras, with a third of the
    samples.
    """
    c = visible.shape[1]
    k = max(int(visible.sum(dim=1).max()), 1)
    rank = visible.to(torch.float32) * c - torch.arange(c, dtype=torch.float32, device=visible.device).view(1, c, 1, 1)
    return rank.topk(k, dim=1).indices  # visible first, then by camera index


def strip_grid(xy: torch.Tensor, cams: torch.Tensor, strip_width: int, n_cam: int) -> torch.Tensor:
    """Per-camera grid xy (B, K, N, P, 2) in [-1, 1] of cameras `cams` (B, K, N, P) -> the same points in
    their camera's part of a strip of `strip_width` columns, (B, N, K*P, 2) (align_corners=False)."""
    b, k, n, p, _ = xy.shape
    w = strip_width // n_cam - 1
    column = ((xy[..., 0] + 1) * w - 1) / 2 + cams.to(xy.dtype) * (w + 1)  # pixel column in the strip
    x = (2 * column + 1) / strip_width - 1
    return torch.stack([x, xy[..., 1]], dim=-1).permute(0, 2, 1, 3, 4).reshape(b, n, k * p, 2)
