"""The 11-number box layout the model works in, and the rigid motions applied to it.

Layout (SparseDrive's, spelled out): `[x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy, vz]` in the
ego frame (x forward, y left, z up). `l` is the length along the heading, `w` the width across it, `h`
the height; Box3D stores size as (length, width, height), so conversions swap the first two. Velocity
is over ground in ego axes (Box3D's convention); vz is carried for layout compatibility and never trained.
"""

from __future__ import annotations

import math

import numpy as np
import torch

X, Y, Z, W, L, H, SIN_YAW, COS_YAW, VX, VY, VZ = range(11)
BOX_DIM = 11


def encode_boxes(center: np.ndarray, size_lwh: np.ndarray, yaw: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """Box fields (M, 3), (M, 3), (M,), (M, 2) -> encoded (M, 11) float32."""
    m = len(center)
    out = np.zeros((m, BOX_DIM), np.float32)
    out[:, X:Z + 1] = center
    size = np.maximum(np.asarray(size_lwh, np.float64), 1e-3)
    out[:, W] = np.log(size[:, 1])
    out[:, L] = np.log(size[:, 0])
    out[:, H] = np.log(size[:, 2])
    out[:, SIN_YAW] = np.sin(yaw)
    out[:, COS_YAW] = np.cos(yaw)
    out[:, VX:VY + 1] = velocity
    return out


def decode_box(box: np.ndarray) -> dict[str, object]:
    """One encoded box (11,) -> the fields of a Box3D / Prediction."""
    b = np.asarray(box, np.float64)
    return {
        "center": (float(b[X]), float(b[Y]), float(b[Z])),
        "size": (math.exp(b[L]), math.exp(b[W]), math.exp(b[H])),
        "yaw": math.atan2(b[SIN_YAW], b[COS_YAW]),
        "velocity": (float(b[VX]), float(b[VY])),
    }


def box_sizes_lwh(box: torch.Tensor) -> torch.Tensor:
    """(..., 11) -> (..., 3) metric length, width, height."""
    return torch.stack([box[..., L], box[..., W], box[..., H]], dim=-1).exp()


def propagate_boxes(box: torch.Tensor, dt: torch.Tensor, prev_to_cur: torch.Tensor) -> torch.Tensor:
    """Move boxes into the next frame: constant velocity for dt seconds, then the ego motion.

    box (B, N, 11) in the previous ego frame, dt (B,) seconds, prev_to_cur (B, 4, 4) mapping previous-ego
    points into the current ego frame. Yaw and velocity are rotated with the ego motion too.
    """
    rot = prev_to_cur[:, :3, :3].to(box.dtype)  # (B, 3, 3)
    trans = prev_to_cur[:, :3, 3].to(box.dtype)  # (B, 3)
    center = box[..., X:Z + 1] + box[..., VX:VZ + 1] * dt.to(box.dtype)[:, None, None]  # (B, N, 3)
    center = torch.einsum("bij,bnj->bni", rot, center) + trans[:, None, :]
    vel = torch.einsum("bij,bnj->bni", rot, box[..., VX:VZ + 1])  # (B, N, 3)
    heading = torch.stack([box[..., COS_YAW], box[..., SIN_YAW]], dim=-1)  # (B, N, 2)
    heading = torch.einsum("bij,bnj->bni", rot[:, :2, :2], heading)
    return torch.cat([center, box[..., W:H + 1], heading[..., 1:2], heading[..., 0:1], vel], dim=-1)


def transform_points_xy(points: torch.Tensor, prev_to_cur: torch.Tensor) -> torch.Tensor:
    """Rigidly move xy points (B, ..., 2) on the ground plane with a (B, 4, 4) transform."""
    rot = prev_to_cur[:, :2, :2].to(points.dtype)  # (B, 2, 2)
    trans = prev_to_cur[:, :2, 3].to(points.dtype)  # (B, 2)
    shape = points.shape
    flat = points.reshape(shape[0], -1, 2)  # (B, P, 2)
    out = torch.einsum("bij,bpj->bpi", rot, flat) + trans[:, None, :]
    return out.reshape(shape)
