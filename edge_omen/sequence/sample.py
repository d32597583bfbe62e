"""A small synthetic sequence that exercises every topic of the format.

Used by the format's tests and by `edge-omen demo` until the simulated world replaces it there. The
images are plain: each box's projected outline is filled in its class colour, and the same polygons
form the ground-truth instance masks, so geometry can be checked from what is written.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np

from .. import geometry
from .records import Box3D, CameraCalibration, CanFrame, Pose, SequenceMeta
from .writer import SequenceWriter

SAMPLE_CAMERAS = ("CAM_FRONT", "CAM_BACK")
_COLOURS = {"car": (200, 120, 40), "pedestrian": (60, 60, 220)}


def sample_cameras(width: int = 160, height: int = 96) -> list[CameraCalibration]:
    f = width / (2 * math.tan(math.radians(70) / 2))  # 70 degree horizontal field of view
    k = (f, 0.0, width / 2, 0.0, f, height / 2, 0.0, 0.0, 1.0)
    out = []
    for name, yaw in zip(SAMPLE_CAMERAS, (0.0, math.pi)):
        ext = geometry.make_transform(geometry.camera_rotation(yaw, math.radians(5)), (1.0, 0.0, 1.6))
        out.append(CameraCalibration(name=name, width=width, height=height, K=k, extrinsic=Pose.from_matrix(ext)))
    return out


def _boxes(t: float) -> list[Box3D]:
    """Two cars and a pedestrian in the ego frame at time t (the ego drives at 2 m/s along +x)."""
    ego = 2.0 * t
    return [
        Box3D(1, "car", (12.0 + 6.0 * t - ego, 3.0, 0.8), (4.5, 1.9, 1.6), 0.0, (6.0, 0.0)),
        Box3D(2, "car", (-15.0 - ego + 2.0 * t, -3.0, 0.8), (4.4, 1.8, 1.5), math.pi, (0.0, 0.0)),
        Box3D(3, "pedestrian", (9.0 - ego, -6.0 + 1.2 * t, 0.9), (0.6, 0.6, 1.8), math.pi / 2, (0.0, 1.2)),
    ]


def _render(cam: CameraCalibration, boxes: list[Box3D]) -> tuple[np.ndarray, np.ndarray]:
    img = np.full((cam.height, cam.width, 3), 90, np.uint8)
    img[cam.height // 2:] = (70, 80, 70)
    mask = np.zeros((cam.height, cam.width), np.uint16)
    depth = [float(np.linalg.norm(b.center)) for b in boxes]
    for b in (boxes[i] for i in np.argsort(depth)[::-1]):  # far first, so near boxes occlude
        uv, d = cam.project(b.corners())
        if (d <= 0.1).any():
            continue
        hull = cv2.convexHull(np.round(uv).astype(np.int32))
        cv2.fillConvexPoly(img, hull, _COLOURS[b.label])
        cv2.fillConvexPoly(mask, hull, b.track_id)
    return img, mask


SAMPLE_START_NS = 1_700_000_000_000_000_000


def write_sample_sequence(path: str | os.PathLike[str], keyframes: int = 20, seed: int = 0,
                          annotated: tuple[str, ...] = ("car", "pedestrian"), start_ns: int = SAMPLE_START_NS,
                          flush_interval_s: float = 1.0) -> Path:
    """Write a deterministic synthetic sequence of `keyframes` keyframes at 2 Hz."""
    rng = np.random.default_rng(seed)
    cams = sample_cameras()
    start = start_ns
    meta = SequenceMeta(sequence_id=Path(path).stem, source="sim", cameras=SAMPLE_CAMERAS,
                        annotated_classes=annotated, pose_source="sim", start_ns=start)
    with SequenceWriter(path, meta, cams, flush_interval_s=flush_interval_s) as w:
        for i in range(keyframes):
            t = i * 0.5
            t_ns = start + i * 500_000_000
            for k in range(50):  # 100 Hz wheel-speed frames between keyframes
                speed = int(200 + rng.integers(0, 3))
                w.write_can(CanFrame(t_ns + k * 10_000_000, 0x1A0, speed.to_bytes(2, "little") + b"\x00" * 6,
                                     channel="can0"))
            boxes = _boxes(t)
            masks = {}
            for cam in cams:
                img, masks[cam.name] = _render(cam, boxes)
                ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
                w.write_image(cam.name, t_ns, jpg.tobytes())
            w.write_pose(t_ns, Pose.from_xy_yaw(2.0 * t, 0.0, 0.0))
            labelled = [b for b in boxes if b.label in annotated]
            w.write_keyframe(t_ns, {c.name: t_ns for c in cams}, boxes=labelled, gt_boxes=boxes, gt_masks=masks)
    return Path(path)
