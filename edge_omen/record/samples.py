"""What sources hand the recorder (CAN frames are `edge_omen.sequence.records.CanFrame`)."""

from __future__ import annotations

from dataclasses import dataclass

from ..sequence.records import Pose


@dataclass(frozen=True)
class CameraFrame:
    camera: str
    t_ns: int
    jpeg: bytes


@dataclass(frozen=True)
class PoseSample:
    t_ns: int
    pose: Pose  # base_link in map
    source: str  # sim, odometry, gnss
