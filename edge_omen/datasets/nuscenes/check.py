"""Checking an export with the devkit: what the devkit reads back equals what the sequences hold.

The devkit loads the exported tables (`NuScenes(...)`) and reports, per sample, its own view: ego poses,
calibrations, each annotation as its `Box` (centre, yaw by pyquaternion), `box_velocity`, and each box
centre projected into each camera by its own `view_points` pipeline (global -> ego -> camera). Those are
compared with the sequences' boxes and calibrations as edge-omen reads them (geometry.py), and the
velocities with this package's `velocity.box_velocity` on the same tables: independent code on both
sides, so a convention slip (w/l order, quaternion order, optical axes, pixel centres) shows up here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ...sequence.reader import SequenceReader
from . import frames
from .classes import CLASS_TO_CATEGORY
from .devkit import run_devkit
from .exporter import scene_name
from .tables import load_tables
from .velocity import box_velocity


@dataclass
class ExportCheck:
    scenes: int = 0
    samples: int = 0
    annotations: int = 0
    projections: int = 0
    max_centre_error_m: float = 0.0
    max_size_error_m: float = 0.0
    max_yaw_error_rad: float = 0.0
    max_pose_error_m: float = 0.0
    max_projection_error_px: float = 0.0
    max_velocity_error_m_s: float = 0.0  # devkit box_velocity vs ours, on the same tables
    max_timestamp_error_us: int = 0
    problems: list[str] = field(default_factory=list)  # structural mismatches (counts, names, identities)

    def ok(self, metres: float = 1e-6, radians: float = 1e-6, pixels: float = 1e-6) -> bool:
        return (not self.problems and self.max_centre_error_m <= metres and self.max_size_error_m <= metres
                and self.max_yaw_error_rad <= radians and self.max_pose_error_m <= metres
                and self.max_projection_error_px <= pixels and self.max_velocity_error_m_s <= metres
                and self.max_timestamp_error_us <= 1)


def _angle(a: float) -> float:
    return abs((a + math.pi) % (2 * math.pi) - math.pi)


def check_export(dataroot: Path, version: str, sequences: Sequence[Path], dump: list[dict[str, Any]] | None = None
                 ) -> ExportCheck:
    """Compare the devkit's reading of `dataroot/version` (or a `dump` it already made) with `sequences`."""
    if dump is None:
        dump = run_devkit(dataroot, version, [{"task": "dump"}])[0]
    tables = load_tables(dataroot, version)
    by_name = {s["name"]: s for s in dump}
    out = ExportCheck()
    for path in sequences:
        reader = SequenceReader(path)
        name = scene_name(reader.meta)
        scene = by_name.get(name)
        if scene is None:
            out.problems.append(f"{name}: not in the devkit's scenes")
            continue
        out.scenes += 1
        keyframes = list(reader.keyframes(with_images=False, with_gt=False))
        if len(keyframes) != len(scene["samples"]):
            out.problems.append(f"{name}: {len(keyframes)} keyframes, the devkit sees {len(scene['samples'])} samples")
            continue
        identity: dict[int, str] = {}
        for kf, sample in zip(keyframes, scene["samples"]):
            _check_sample(out, name, kf, sample, identity, tables)
    return out


def _check_sample(out: ExportCheck, name: str, kf: Any, sample: dict[str, Any], identity: dict[int, str],
                  tables: Any) -> None:
    out.samples += 1
    where = f"{name} keyframe {kf.index}"
    out.max_timestamp_error_us = max(out.max_timestamp_error_us, abs(sample["timestamp"] * 1000 - kf.timestamp_ns) // 1000)
    ego = frames.pose_from_record(sample["ego_pose"])
    out.max_pose_error_m = max(out.max_pose_error_m, float(np.abs(ego.matrix() - kf.ego_pose.matrix()).max()))
    boxes = [b for b in (kf.boxes or ()) if b.label in CLASS_TO_CATEGORY]
    anns = sample["annotations"]
    if len(boxes) != len(anns):
        out.problems.append(f"{where}: {len(boxes)} boxes, the devkit sees {len(anns)} annotations")
        return
    pose = kf.ego_pose.matrix()
    yaw0 = math.atan2(pose[1, 0], pose[0, 0])
    for b, a in zip(boxes, anns):
        out.annotations += 1
        if a["category_name"] != CLASS_TO_CATEGORY[b.label]:
            out.problems.append(f"{where}: track {b.track_id} is {b.label}, the devkit says {a['category_name']}")
        if identity.setdefault(b.track_id, a["instance_token"]) != a["instance_token"]:
            out.problems.append(f"{where}: track {b.track_id} maps to two instances")
        centre = pose[:3, :3] @ np.asarray(b.center) + pose[:3, 3]
        out.max_centre_error_m = max(out.max_centre_error_m, float(np.abs(centre - a["translation"]).max()))
        w, l, h = a["size"]
        out.max_size_error_m = max(out.max_size_error_m, float(np.abs(np.subtract(b.size, (l, w, h))).max()))
        out.max_yaw_error_rad = max(out.max_yaw_error_rad, _angle(b.yaw + yaw0 - a["yaw"]))
        ours = box_velocity(tables, a["token"])
        theirs = np.array([np.nan if v is None else v for v in a["velocity"]])
        if not np.array_equal(np.isnan(ours), np.isnan(theirs)):
            out.problems.append(f"{where}: track {b.track_id}: velocity known on one side only")
        elif not np.isnan(ours).any():
            out.max_velocity_error_m_s = max(out.max_velocity_error_m_s, float(np.abs(ours - theirs).max()))
    if len({a["instance_token"] for a in anns}) != len(anns):
        out.problems.append(f"{where}: an instance appears twice")
    for cam_name, cam in sample["cameras"].items():
        calib = kf.cameras.get(cam_name)
        if calib is None:
            out.problems.append(f"{where}: the devkit has camera {cam_name}, the sequence does not")
            continue
        if not boxes:
            continue
        uv, depth = calib.project(np.array([b.center for b in boxes]))
        theirs = np.asarray(cam["projections"], dtype=np.float64)
        in_front = (depth > 0.5) & (theirs[:, 2] > 0.5)  # behind the camera, pixels mean nothing
        out.projections += int(in_front.sum())
        if in_front.any():
            err = np.abs(uv[in_front] - theirs[in_front, :2]).max()
            out.max_projection_error_px = max(out.max_projection_error_px, float(err))
