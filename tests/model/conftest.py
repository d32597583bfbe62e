"""Tiny models and hand-made frames, so model tests take milliseconds."""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import pytest
import torch

from edge_omen import geometry
from edge_omen.model import FrameInput, ModelConfig, SparseDrive
from edge_omen.model.config import preset


def cameras_lidar2img(cfg: ModelConfig, n_cam: int = 2) -> torch.Tensor:
    """(n_cam, 4, 4) for 90-degree cameras looking out at yaws 0, 2pi/n, ... from 1.6 m, tilted down 0.05 rad."""
    f = cfg.image_width / (2 * math.tan(math.radians(45)))
    k = np.eye(4)
    k[0, 0], k[1, 1], k[0, 2], k[1, 2] = f, f, cfg.image_width / 2, cfg.image_height / 2
    mats = []
    for i in range(n_cam):
        ext = geometry.make_transform(geometry.camera_rotation(2 * math.pi * i / n_cam, 0.05), (0.0, 0.0, 1.6))
        mats.append(k @ geometry.invert(ext))
    return torch.tensor(np.stack(mats), dtype=torch.float32)


def _make_frame(cfg: ModelConfig, batch: int = 2, n_cam: int = 2, t: float = 0.0, seed: int = 0,
                pose: np.ndarray | None = None) -> FrameInput:
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (batch, n_cam, 3, cfg.image_height, cfg.image_width), dtype=torch.uint8, generator=g)
    pose_t = torch.eye(4, dtype=torch.float64) if pose is None else torch.as_tensor(pose, dtype=torch.float64)
    return FrameInput(images, cameras_lidar2img(cfg, n_cam)[None].repeat(batch, 1, 1, 1),
                      torch.full((batch,), t, dtype=torch.float64), pose_t[None].repeat(batch, 1, 1))


@pytest.fixture
def tiny_cfg() -> ModelConfig:
    return preset("tiny")


@pytest.fixture
def tiny_model(tiny_cfg: ModelConfig) -> SparseDrive:
    torch.manual_seed(0)
    return SparseDrive(tiny_cfg, ["car", "pedestrian"])


@pytest.fixture
def make_frame() -> Callable[..., FrameInput]:
    return _make_frame


@pytest.fixture
def lidar2img() -> Callable[..., torch.Tensor]:
    return cameras_lidar2img
