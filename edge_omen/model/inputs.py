"""Keyframe -> model input: decode each camera's JPEG (OpenCV), resize to the model's input size, and scale
the camera's ego->image matrix (lidar2img) to match; the keyframe's map as points (sequence/map_points.py). Shared
by training and inference so both see the same pixels.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from ..errors import BadInput
from ..sequence.records import Keyframe
from ..sequence.map_points import keyframe_points, pad_points
from .sparse_drive import FrameInput


def decode_image(jpeg: bytes, size_hw: tuple[int, int], where: str) -> np.ndarray:
    """JPEG bytes -> (3, H, W) uint8 BGR at the given size."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise BadInput(f"{where}: image is not a decodable JPEG")
    h, w = size_hw
    if img.shape[:2] != (h, w):
        shrink = img.shape[0] > h
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return np.ascontiguousarray(img.transpose(2, 0, 1))  # (3, H, W)


def resize_matrix(width: int, height: int, size_hw: tuple[int, int]) -> np.ndarray:
    """4x4 taking (u*d, v*d, d, 1) of a width x height image to the resized image (pixel centres at integers)."""
    sx, sy = size_hw[1] / width, size_hw[0] / height
    return np.array([[sx, 0.0, 0.5 * (sx - 1), 0.0], [0.0, sy, 0.5 * (sy - 1), 0.0],
                     [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def keyframe_arrays(kf: Keyframe, cameras: tuple[str, ...], size_hw: tuple[int, int], where: str = ""
                    ) -> tuple[np.ndarray, np.ndarray]:
    """-> images (N_cam, 3, H, W) uint8 and lidar2img (N_cam, 4, 4) float32 in input pixels."""
    images, mats = [], []
    for cam in cameras:
        if cam not in kf.images or cam not in kf.cameras:
            raise BadInput(f"{where} keyframe {kf.index}: no image or calibration for camera {cam}")
        calib = kf.cameras[cam]
        images.append(decode_image(kf.images[cam], size_hw, f"{where} keyframe {kf.index} {cam}"))
        mats.append(resize_matrix(calib.width, calib.height, size_hw) @ calib.ego_to_image())
    return np.stack(images), np.stack(mats).astype(np.float32)


def frame_input(kf: Keyframe, cameras: tuple[str, ...], size_hw: tuple[int, int], where: str = "",
                map_range_m: float | None = None) -> FrameInput:
    """One keyframe as a batch of one; with map_range_m (for a model that reads the map), its map's points
    within that range."""
    images, lidar2img = keyframe_arrays(kf, cameras, size_hw, where)
    frame = FrameInput(
        images=torch.from_numpy(images)[None],
        lidar2img=torch.from_numpy(lidar2img)[None],
        timestamp=torch.tensor([kf.timestamp_ns / 1e9], dtype=torch.float64),
        ego_pose=torch.from_numpy(kf.ego_pose.matrix())[None].double(),
    )
    points = None if map_range_m is None else keyframe_points(kf, map_range_m)
    if points is not None:
        pts, valid = pad_points([points])
        frame.map_points, frame.map_valid = torch.from_numpy(pts), torch.from_numpy(valid)
    return frame
