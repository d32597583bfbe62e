"""Hand-made geometry for the filter tests: a known camera, rectangular masks, proposals from pixels."""

from __future__ import annotations

import math

import numpy as np

from edge_omen import geometry
from edge_omen.continual.proposals import Proposal
from edge_omen.segment.instance import Instance
from edge_omen.sequence.records import CameraCalibration, Pose

W, H, F = 100, 80, 100.0  # a 100 x 80 pinhole camera, focal 100 px, principal point (50, 40)


def camera(name: str = "CAM_FRONT", yaw: float = 0.0, at: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> CameraCalibration:
    ext = geometry.make_transform(geometry.camera_rotation(yaw), at)
    return CameraCalibration(name, W, H, (F, 0.0, W / 2, 0.0, F, H / 2, 0.0, 0.0, 1.0), Pose.from_matrix(ext))


def rect_mask(label: str, x0: int, y0: int, x1: int, y1: int, score: float = 0.9) -> Instance:
    """A mask covering pixel columns x0..x1-1 and rows y0..y1-1 of a W x H image."""
    return Instance(label, score, (float(x0), float(y0), float(x1), float(y1)), (H, W), (x0, y0),
                    np.ones((y1 - y0, x1 - x0), bool))


def proposal(keypoints, track_id: int = 1, score: float = 0.9, label: str = "car",
             center=(10.0, 0.0, 0.0)) -> Proposal:
    kp = np.asarray(keypoints, np.float32).reshape(-1, 3)
    return Proposal(track_id, label, score, tuple(center), (4.0, 2.0, 1.5), 0.0, (0.0, 0.0), kp,
                    np.zeros((4, 2), np.float32), np.zeros((4, 2), np.float32), np.zeros(4, bool))


def ego_point_at_pixel(u: float, v: float, depth: float, cam_yaw: float = 0.0) -> list[float]:
    """The ego point `depth` metres in front of a camera at the origin looking along `cam_yaw`, at pixel (u, v)."""
    x_opt, y_opt = (u - W / 2) / F * depth, (v - H / 2) / F * depth
    fwd = np.array([math.cos(cam_yaw), math.sin(cam_yaw), 0.0])
    left = np.array([-math.sin(cam_yaw), math.cos(cam_yaw), 0.0])
    return list(fwd * depth - left * x_opt - np.array([0, 0, 1.0]) * y_opt)
