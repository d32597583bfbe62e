"""Rigid transforms, quaternions and pinhole projection shared by the world, the model and the filter.

Conventions (also in storage/sequence.md): ego frame `base_link` is x forward, y left, z up; camera
frames are optical (x right, y down, z forward); quaternions are (x, y, z, w) as in Foxglove; a pose
maps child coordinates into its parent: p_parent = R @ p_child + t.
"""

from __future__ import annotations

import math

import numpy as np

# Columns are the optical axes (x right, y down, z forward) written in ego axes for a camera that
# looks along ego +x.
OPTICAL_IN_EGO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def quat_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def quat_to_matrix(q: tuple[float, float, float, float] | np.ndarray) -> np.ndarray:
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 0.0:
        raise ValueError(f"quaternion {q} has zero norm")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r: np.ndarray) -> tuple[float, float, float, float]:
    """Rotation matrix -> unit quaternion (x, y, z, w), w >= 0."""
    m = np.asarray(r, dtype=np.float64)
    t = m[0, 0] + m[1, 1] + m[2, 2]
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    return (x, y, z, w)


def yaw_of_matrix(r: np.ndarray) -> float:
    return math.atan2(r[1, 0], r[0, 0])


def transform(t_ab: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (..., 3)."""
    return points_b @ t_ab[:3, :3].T + t_ab[:3, 3]


def make_transform(rotation: np.ndarray, translation: np.ndarray | tuple[float, ...]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


def invert(t_ab: np.ndarray) -> np.ndarray:
    r = t_ab[:3, :3]
    return make_transform(r.T, -r.T @ t_ab[:3, 3])


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def camera_rotation(yaw: float, pitch_down: float = 0.0) -> np.ndarray:
    """Rotation of an optical camera frame in the ego frame, looking along `yaw`, tilted down by `pitch_down`."""
    return rot_z(yaw) @ rot_y(pitch_down) @ OPTICAL_IN_EGO


def box_corners(center: np.ndarray, size: np.ndarray, yaw: float) -> np.ndarray:
    """The 8 corners (8, 3) of a box with size (length, width, height): bottom face first, counter-clockwise."""
    l, w, h = (float(v) / 2.0 for v in size)
    local = np.array(
        [[l, w, -h], [-l, w, -h], [-l, -w, -h], [l, -w, -h], [l, w, h], [-l, w, h], [-l, -w, h], [l, -w, h]]
    )
    return local @ rot_z(yaw).T + np.asarray(center, dtype=np.float64)


def project(k: np.ndarray, ego_to_camera: np.ndarray, points_ego: np.ndarray, min_depth: float = 1e-5
            ) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole-project ego points (N, 3) -> pixel coordinates (N, 2) and depth (N,). Depth <= min_depth is behind."""
    cam = transform(ego_to_camera, np.asarray(points_ego, dtype=np.float64))  # (N, 3)
    depth = cam[:, 2]
    uvw = cam @ np.asarray(k, dtype=np.float64).T  # (N, 3)
    uv = uvw[:, :2] / np.maximum(depth, min_depth)[:, None]
    return uv, depth
