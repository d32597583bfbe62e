"""Anchors: where the instances start, how a box is embedded, and the per-class motion anchors.

* Detection anchors: N boxes in the ego frame, initialised by k-means over training box centres (sizes:
  the mean training size, yaw 0, velocity 0) and learnable afterwards [SparseDrive: kmeans anchors].
* AnchorEncoder: box (11 numbers) -> D-dim "anchor embedding", the positional part of every query
  [SparseBox3DEncoder: separate MLPs for position, size, yaw and velocity, concatenated].
* Motion anchors: per class, K typical future trajectories (T steps, xy) in the agent's own frame (x along
  its heading), from k-means over ground-truth futures [SparseDrive: kmeans_motion_6.npy].
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
import torch.nn as nn
from scipy.cluster.vq import kmeans2

from .box import BOX_DIM, COS_YAW, H, L, SIN_YAW, VX, VZ, W, X, Z
from .config import ModelConfig

DEFAULT_SIZE_LWH = (4.5, 1.9, 1.6)  # used when there are no training boxes at all


def ring_anchors(n: int, max_range: float, size_lwh: tuple[float, float, float] = DEFAULT_SIZE_LWH,
                 seed: int = 0) -> np.ndarray:
    """N anchors spread over the ground out to max_range, densest near the ego (no data needed)."""
    rng = np.random.default_rng(seed)
    r = max_range * np.sqrt(rng.uniform(0.0, 1.0, n))  # uniform over the disc
    a = rng.uniform(-math.pi, math.pi, n)
    centres = np.stack([r * np.cos(a), r * np.sin(a), np.full(n, size_lwh[2] / 2)], axis=1)
    return _anchor_table(centres, np.asarray(size_lwh))


def kmeans_anchors(centres: np.ndarray, sizes_lwh: np.ndarray, n: int, max_range: float, seed: int = 0) -> np.ndarray:
    """k-means over training box centres (M, 3) -> anchors (n, 11); too few boxes are padded with a ring."""
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    keep = np.linalg.norm(centres[:, :2], axis=1) <= max_range
    centres, sizes = centres[keep], np.asarray(sizes_lwh, np.float64).reshape(-1, 3)[keep]
    size = sizes.mean(axis=0) if len(sizes) else np.asarray(DEFAULT_SIZE_LWH)
    if len(np.unique(centres.round(2), axis=0)) < 2 * n:
        return ring_anchors(n, max_range, tuple(size), seed)
    return _anchor_table(_kmeans(centres, n, seed), size)


def _anchor_table(centres: np.ndarray, size_lwh: np.ndarray) -> np.ndarray:
    out = np.zeros((len(centres), BOX_DIM), np.float32)
    out[:, X:Z + 1] = centres
    out[:, W], out[:, L], out[:, H] = np.log(size_lwh[1]), np.log(size_lwh[0]), np.log(size_lwh[2])
    out[:, COS_YAW] = 1.0
    return out


def default_motion_anchors(num_modes: int, steps: int, dt: float = 0.5) -> np.ndarray:
    """Generic (K, T, 2) agent-frame anchors: standing still, going straight at a few speeds, turning."""
    t = np.arange(1, steps + 1) * dt
    modes = [np.zeros((steps, 2))]
    for speed, turn in [(2.0, 0.0), (6.0, 0.0), (10.0, 0.0), (5.0, 0.15), (5.0, -0.15), (14.0, 0.0), (3.0, 0.3)]:
        heading = turn * t
        step = np.stack([np.cos(heading), np.sin(heading)], axis=1) * speed * dt
        modes.append(np.cumsum(step, axis=0))
    return np.stack(modes[:num_modes]).astype(np.float32)


def kmeans_motion_anchors(trajectories: np.ndarray, num_modes: int, steps: int, seed: int = 0) -> np.ndarray:
    """Agent-frame futures (M, T, 2), all steps valid -> (K, T, 2) anchors; generic ones if too few."""
    trajectories = np.asarray(trajectories, np.float64).reshape(-1, steps, 2)
    flat = trajectories.reshape(len(trajectories), steps * 2)  # (M, T*2)
    if len(flat) == 0 or len(np.unique(flat.round(1), axis=0)) < 4 * num_modes:
        return default_motion_anchors(num_modes, steps)
    means = _kmeans(flat, num_modes, seed)
    order = np.argsort(np.linalg.norm(means[:, -2:], axis=1))  # slowest first, for readable tables
    return means[order].reshape(num_modes, steps, 2).astype(np.float32)


def _kmeans(points: np.ndarray, k: int, seed: int) -> np.ndarray:
    """k-means++ centres (k, D); callers make sure there are enough distinct points."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy warns about empty clusters; they are re-seeded below
        means, assign = kmeans2(points, k, minit="++", seed=seed)
    empty = np.setdiff1d(np.arange(k), assign)
    if len(empty):  # re-seed empty clusters with random training points
        means[empty] = points[np.random.default_rng(seed).choice(len(points), len(empty), replace=False)]
    return means


def _mlp(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, c_out), nn.ReLU(inplace=True), nn.LayerNorm(c_out),
                         nn.Linear(c_out, c_out), nn.ReLU(inplace=True), nn.LayerNorm(c_out))


class AnchorEncoder(nn.Module):
    """Box (..., 11) -> anchor embedding (..., D): position, size, yaw and velocity parts concatenated."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.pos_scale = cfg.max_range_m / 2
        self.pos = _mlp(3, d // 2)
        self.size = _mlp(3, d // 8)
        self.yaw = _mlp(2, d // 8)
        self.vel = _mlp(3, d - d // 2 - 2 * (d // 8))

    def forward(self, box: torch.Tensor) -> torch.Tensor:
        return torch.cat([
            self.pos(box[..., X:Z + 1] / self.pos_scale),
            self.size(box[..., W:H + 1]),
            self.yaw(box[..., SIN_YAW:COS_YAW + 1]),
            self.vel(box[..., VX:VZ + 1] / 5.0),
        ], dim=-1)
