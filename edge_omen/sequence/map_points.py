"""A sequence's map as points: its centre lines, each point with its direction, in a keyframe's ego frame.

The model reads the map as a set of points, not as polylines (model/map_context.py), and the bird's-eye
views draw it from the same points: each is (x, y, tangent x, tangent y, walkway), 2 m apart along every
line, the nearest MAP_POINTS to the ego within range. Lines are resampled once per map (in the map
frame: `lane_points`) and moved into each keyframe's ego frame (`points_in_ego`); training, inference
and the pictures share it, so all see the same points. numpy only: readers that draw need no torch.
"""

from __future__ import annotations

import functools

import numpy as np

from .records import Keyframe, LaneMap

MAP_SPACING_M = 2.0
MAP_POINTS = 1024  # at most this many, nearest first: a four-way junction within 60 m holds ~900
POINT_FEATURES = 5  # x, y, tx, ty, walkway (0: lane, 1: pavement or crosswalk)


@functools.lru_cache(maxsize=8)
def lane_points(lane_map: LaneMap) -> np.ndarray:
    """(Q, 5) float64 in the map frame: every line resampled at MAP_SPACING_M, with its unit tangent.
    Cached, read-only: every keyframe of a sequence carries the same map, and inference asks per keyframe."""
    out = []
    for lane in lane_map.lanes:
        xy = np.asarray(lane.points, np.float64)
        seg = np.diff(xy, axis=0)
        length = np.linalg.norm(seg, axis=1)
        keep = length > 1e-6
        if not keep.any():
            continue
        xy = np.concatenate([xy[:1], xy[1:][keep]])
        s = np.concatenate([[0.0], np.cumsum(length[keep])])
        at = np.linspace(0.0, s[-1], max(int(s[-1] / MAP_SPACING_M), 1) + 1)
        piece = np.clip(np.searchsorted(s, at, side="right") - 1, 0, len(s) - 2)  # the segment each point is on
        f = (at - s[piece]) / (s[piece + 1] - s[piece])
        p = xy[piece] + f[:, None] * (xy[piece + 1] - xy[piece])
        t = (xy[piece + 1] - xy[piece]) / (s[piece + 1] - s[piece])[:, None]
        walk = np.full((len(at), 1), float(lane.kind != "lane"))
        out.append(np.concatenate([p, t, walk], axis=1))
    points = np.concatenate(out) if out else np.zeros((0, POINT_FEATURES))
    points.flags.writeable = False
    return points


def points_in_ego(points: np.ndarray, ego_pose: np.ndarray, max_range: float, limit: int = MAP_POINTS
                  ) -> np.ndarray:
    """Map-frame points (Q, 5) -> (q, 5) float32 in the ego frame of `ego_pose` (4x4 base_link in map),
    within max_range of the ego, nearest first, at most `limit`."""
    if not len(points):
        return np.zeros((0, POINT_FEATURES), np.float32)
    r = ego_pose[:2, :2].T  # map -> ego rotation (yaw only matters for points on the ground)
    xy = (points[:, :2] - ego_pose[:2, 3]) @ r.T
    tangent = points[:, 2:4] @ r.T
    dist = np.hypot(xy[:, 0], xy[:, 1])
    near = np.flatnonzero(dist <= max_range)
    near = near[np.argsort(dist[near], kind="stable")[:limit]]
    return np.concatenate([xy[near], tangent[near], points[near, 4:5]], axis=1).astype(np.float32)


def keyframe_points(kf: Keyframe, max_range: float) -> np.ndarray | None:
    """A keyframe's map in its ego frame (points_in_ego), or None when its sequence has no map."""
    if kf.lane_map is None:
        return None
    return points_in_ego(lane_points(kf.lane_map), kf.ego_pose.matrix(), max_range)


def pad_points(per_frame: list[np.ndarray | None]) -> tuple[np.ndarray, np.ndarray]:
    """One (q_b, 5) array (or None: no map) per batch element -> (B, Q, 5) float32 and valid (B, Q) bool."""
    q = max([len(p) for p in per_frame if p is not None], default=0)
    out = np.zeros((len(per_frame), q, POINT_FEATURES), np.float32)
    valid = np.zeros((len(per_frame), q), bool)
    for b, p in enumerate(per_frame):
        if p is not None:
            out[b, :len(p)] = p
            valid[b, :len(p)] = True
    return out, valid
