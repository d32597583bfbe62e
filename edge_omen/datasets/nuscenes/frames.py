"""Conventions between nuScenes records and edge-omen's (storage/sequence.md), both ways.

nuScenes: boxes in the global frame, `size` = [width, length, height], `rotation` a quaternion
[w, x, y, z]; the ego frame is x forward, y left, z up (origin at the rear axle, on the ground), as
base_link; camera sensor frames are optical (x right, y down, z forward), as ours; `ego_pose` is the
vehicle in the global frame (= our map -> base_link); velocities (the devkit's `box_velocity`) are
global. edge-omen: boxes in the keyframe's ego frame, size (length, width, height), yaw about +z,
velocity over ground in ego axes, quaternions (x, y, z, w).

A box keeps only its yaw in the ego frame: nuScenes boxes turn about the vertical only, and so does a
box after moving into an ego frame whose pose is yaw-only (nuScenes' and the simulator's are, to float
precision).
"""

from __future__ import annotations

import re
from typing import Any, Sequence

import numpy as np

from ... import geometry
from ...errors import BadInput
from ...sequence.records import CameraCalibration, Pose


def quat_wxyz_to_xyzw(q: Sequence[float]) -> tuple[float, float, float, float]:
    w, x, y, z = (float(v) for v in q)
    return (x, y, z, w)


def quat_xyzw_to_wxyz(q: Sequence[float]) -> list[float]:
    x, y, z, w = (float(v) for v in q)
    return [w, x, y, z]


def pose_from_record(record: dict[str, Any]) -> Pose:
    """An ego_pose or calibrated_sensor record (child in parent) -> Pose."""
    t = record["translation"]
    return Pose((float(t[0]), float(t[1]), float(t[2])), quat_wxyz_to_xyzw(record["rotation"]))


def pose_to_record(pose: Pose) -> dict[str, list[float]]:
    return {"translation": [float(v) for v in pose.translation], "rotation": quat_xyzw_to_wxyz(pose.rotation)}


def box_to_ego(translation: Sequence[float], size_wlh: Sequence[float], rotation_wxyz: Sequence[float],
               ego: Pose) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
    """A global nuScenes box -> (centre, size (l, w, h), yaw) in the ego frame of `ego`."""
    ego_m = ego.matrix()
    inv = geometry.invert(ego_m)
    c = geometry.transform(inv, np.asarray(translation, dtype=np.float64))
    r = inv[:3, :3] @ geometry.quat_to_matrix(quat_wxyz_to_xyzw(rotation_wxyz))
    w, l, h = (float(v) for v in size_wlh)
    return (float(c[0]), float(c[1]), float(c[2])), (l, w, h), geometry.yaw_of_matrix(r)


def box_to_global(center: Sequence[float], size_lwh: Sequence[float], yaw: float, ego: Pose) -> dict[str, list[float]]:
    """An ego-frame box (a Box3D's or a Prediction's centre, size, yaw) -> nuScenes `translation`,
    `size` [w, l, h] and `rotation` [w, x, y, z]."""
    ego_m = ego.matrix()
    c = geometry.transform(ego_m, np.asarray(center, dtype=np.float64))
    r = ego_m[:3, :3] @ geometry.rot_z(yaw)
    l, w, h = size_lwh
    return {"translation": [float(v) for v in c], "size": [float(w), float(l), float(h)],
            "rotation": quat_xyzw_to_wxyz(geometry.matrix_to_quat(r))}


def velocity_to_ego(v_global: Sequence[float], ego: Pose) -> tuple[float, float]:
    """A global velocity (vx, vy[, vz]) -> over ground in ego axes."""
    v = np.zeros(3)
    v[: len(v_global)] = v_global
    ve = geometry.quat_to_matrix(ego.rotation).T @ v
    return float(ve[0]), float(ve[1])


def velocity_to_global(v_ego: Sequence[float], ego: Pose) -> list[float]:
    r = geometry.quat_to_matrix(ego.rotation)
    vg = r @ np.array([float(v_ego[0]), float(v_ego[1]), 0.0])
    return [float(vg[0]), float(vg[1])]


def camera_extrinsic(sensor: Pose, camera_ego: Pose, keyframe_ego: Pose) -> Pose:
    """The camera's pose in the keyframe's base_link.

    nuScenes takes each camera's image at its own instant, with its own ego pose, a few tens of
    milliseconds from the keyframe (the lidar sweep). Folding that ego motion into the extrinsic,
    keyframe base_link <- map <- base_link at exposure <- camera, makes ego points project where the
    devkit projects them, with the one ego pose per keyframe the sequence format has."""
    m = geometry.invert(keyframe_ego.matrix()) @ camera_ego.matrix() @ sensor.matrix()
    return Pose.from_matrix(m)


def intrinsic_matrix(intrinsic: Any, channel: str, where: str) -> np.ndarray:
    """A calibrated_sensor's `camera_intrinsic`, checked to be a 3x3 pinhole matrix."""
    try:
        k = np.asarray(intrinsic, dtype=np.float64)
    except (TypeError, ValueError):
        k = np.zeros(0)
    if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise BadInput(f"{where}: camera_intrinsic of {channel} is not a 3x3 pinhole matrix: {intrinsic!r}")
    return k


def calibration(channel: str, width: int, height: int, k: np.ndarray, extrinsic: Pose) -> CameraCalibration:
    return CameraCalibration(name=channel, width=int(width), height=int(height),
                             K=tuple(float(v) for v in np.asarray(k).reshape(-1)), extrinsic=extrinsic)


# --- visibility -------------------------------------------------------------------------------------
# nuScenes stores visibility as one of four bins of the fraction of the object visible in all cameras
# (tokens "1".."4", levels "v0-40", "v40-60", "v60-80", "v80-100"). Import takes a bin's middle; export
# writes the bin a fraction falls in, so import -> export -> import is stable.
_LEVEL = re.compile(r"^v(\d+)-(\d+)$")
VISIBILITY_BINS: tuple[tuple[str, str, float, float], ...] = (
    ("1", "v0-40", 0.0, 0.4), ("2", "v40-60", 0.4, 0.6), ("3", "v60-80", 0.6, 0.8), ("4", "v80-100", 0.8, 1.0),
)
VISIBILITY_DESCRIPTIONS = {
    "1": "visibility of whole object is between 0 and 40%",
    "2": "visibility of whole object is between 40 and 60%",
    "3": "visibility of whole object is between 60 and 80%",
    "4": "visibility of whole object is between 80 and 100%",
}


def visibility_from_level(level: str, where: str) -> float:
    m = _LEVEL.match(str(level))
    if not m or not 0 <= int(m.group(1)) < int(m.group(2)) <= 100:
        raise BadInput(f"{where}: visibility level {level!r} is not of the form vLO-HI (percent)")
    return (int(m.group(1)) + int(m.group(2))) / 200.0


def visibility_token(fraction: float) -> str:
    for token, _, lo, hi in VISIBILITY_BINS:
        if fraction < hi:
            return token
    return VISIBILITY_BINS[-1][0]

