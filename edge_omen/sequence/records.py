"""Typed records that cross module boundaries: what a sequence file holds, decoded."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from .. import geometry

if TYPE_CHECKING:  # python-can is imported where frames meet a bus, not by every reader of a sequence
    import can

Source = Literal["sim", "drive", "pack", "import"]


@dataclass(frozen=True)
class Pose:
    """A rigid transform child -> parent (the child frame's pose in the parent frame)."""

    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # quaternion x, y, z, w

    @classmethod
    def identity(cls) -> Pose:
        return cls((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))

    @classmethod
    def from_xy_yaw(cls, x: float, y: float, yaw: float, z: float = 0.0) -> Pose:
        return cls((float(x), float(y), float(z)), geometry.quat_from_yaw(yaw))

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> Pose:
        t = m[:3, 3]
        return cls((float(t[0]), float(t[1]), float(t[2])), geometry.matrix_to_quat(m[:3, :3]))

    def matrix(self) -> np.ndarray:
        return geometry.make_transform(geometry.quat_to_matrix(self.rotation), self.translation)

    @property
    def yaw(self) -> float:
        return geometry.yaw_of_matrix(geometry.quat_to_matrix(self.rotation))


@dataclass(frozen=True)
class CameraCalibration:
    """Intrinsics of a rectified pinhole camera plus its extrinsic (camera pose in base_link)."""

    name: str  # e.g. CAM_FRONT; also the camera's frame id
    width: int
    height: int
    K: tuple[float, ...]  # 3x3 row-major
    extrinsic: Pose  # optical camera frame -> base_link
    D: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    distortion_model: str = "plumb_bob"

    @property
    def k_matrix(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64).reshape(3, 3)

    def ego_to_camera(self) -> np.ndarray:
        return geometry.invert(self.extrinsic.matrix())

    def ego_to_image(self) -> np.ndarray:
        """4x4 matrix taking homogeneous ego points to (u·d, v·d, d, 1): the model's lidar2img."""
        k4 = np.eye(4)
        k4[:3, :3] = self.k_matrix
        return k4 @ self.ego_to_camera()

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ego points (N, 3) -> pixels (N, 2) and depth (N,)."""
        return geometry.project(self.k_matrix, self.ego_to_camera(), points_ego)


@dataclass(frozen=True)
class Box3D:
    """A 3D box in the ego frame at one keyframe (conventions in storage/sequence.md)."""

    track_id: int
    label: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]  # length, width, height
    yaw: float
    velocity: tuple[float, float] = (0.0, 0.0)  # over ground, ego axes
    visibility: float = 1.0
    weight: float = 1.0

    def problems(self) -> list[str]:
        """What is wrong with this box, if anything (non-finite values, non-positive size, ...)."""
        out = []
        numbers = (*self.center, *self.size, self.yaw, *self.velocity, self.visibility, self.weight)
        if not all(math.isfinite(v) for v in numbers):
            out.append("non-finite value")
        if not all(s > 0 for s in self.size):
            out.append(f"size {self.size} not positive")
        if not 0.0 <= self.visibility <= 1.0:
            out.append(f"visibility {self.visibility} outside [0, 1]")
        if self.weight < 0:
            out.append(f"weight {self.weight} negative")
        if self.track_id < 1:
            out.append(f"track_id {self.track_id} < 1")
        return out

    def corners(self) -> np.ndarray:
        return geometry.box_corners(np.array(self.center), np.array(self.size), self.yaw)


@dataclass(frozen=True)
class CanFrame:
    """A raw CAN / CAN-FD frame with every flag python-can carries."""

    timestamp_ns: int
    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_remote_frame: bool = False
    is_error_frame: bool = False
    is_fd: bool = False
    bitrate_switch: bool = False
    error_state_indicator: bool = False
    dlc: int | None = None  # None: len(data)
    channel: str | None = None

    def __post_init__(self) -> None:
        if self.dlc is None:
            object.__setattr__(self, "dlc", len(self.data))

    @property
    def length(self) -> int:
        assert self.dlc is not None
        return self.dlc

    @classmethod
    def from_can(cls, msg: can.Message) -> CanFrame:
        return cls(
            timestamp_ns=round(msg.timestamp * 1e9),
            arbitration_id=msg.arbitration_id,
            data=bytes(msg.data),
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            is_error_frame=msg.is_error_frame,
            is_fd=msg.is_fd,
            bitrate_switch=msg.bitrate_switch,
            error_state_indicator=msg.error_state_indicator,
            dlc=msg.dlc,
            channel=None if msg.channel is None else str(msg.channel),
        )

    def to_can(self) -> can.Message:
        import can

        return can.Message(
            timestamp=self.timestamp_ns / 1e9,
            arbitration_id=self.arbitration_id,
            data=self.data,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            is_error_frame=self.is_error_frame,
            is_fd=self.is_fd,
            bitrate_switch=self.bitrate_switch,
            error_state_indicator=self.error_state_indicator,
            dlc=self.length,
            channel=self.channel,
        )


LaneKind = Literal["lane", "pavement", "crosswalk"]


@dataclass(frozen=True)
class Lane:
    """One centre line of a map: a lane in its driving direction, or a pavement or crosswalk."""

    lane_id: int
    kind: LaneKind
    points: tuple[tuple[float, float], ...]  # (x, y) metres in the map frame, in order; at least two

    def __post_init__(self) -> None:
        if len(self.points) < 2:
            raise ValueError(f"lane {self.lane_id} needs at least two points")
        if not all(math.isfinite(v) for p in self.points for v in p):
            raise ValueError(f"lane {self.lane_id} has a non-finite point")


@dataclass(frozen=True)
class LaneMap:
    """The map around a drive (an HD map's lane graph, or the simulated world's roads): what tells a
    forecaster where agents can go, which their boxes and history alone do not."""

    lanes: tuple[Lane, ...]

    def in_ego_frame(self, ego_pose: Pose, kinds: tuple[LaneKind, ...] = ("lane",)) -> list[np.ndarray]:
        """Each lane of the given kinds as an (N, 2) array in the ego frame of `ego_pose` (base_link in map)."""
        m = np.linalg.inv(ego_pose.matrix())
        out = []
        for lane in self.lanes:
            if lane.kind in kinds:
                xy = np.asarray(lane.points, np.float64)
                out.append(xy @ m[:2, :2].T + m[:2, 3])
        return out


@dataclass(frozen=True)
class SequenceMeta:
    """Who wrote a sequence and what it is; stored as the file's `edge_omen.sequence` metadata record."""

    sequence_id: str
    source: Source
    cameras: tuple[str, ...]
    keyframe_hz: float = 2.0
    annotated_classes: tuple[str, ...] = ()  # classes labelled here; others may be visible, unlabelled
    sim_version: str | None = None
    pose_source: str = "unknown"  # sim, odometry, gnss, ...
    start_ns: int = 0
    format_version: str = ""  # filled in by the writer, checked by the reader
    extra: dict[str, str] = field(default_factory=dict)


@dataclass
class Keyframe:
    """Everything a keyframe holds, time-aligned: images, calibration, ego pose, labels."""

    index: int
    timestamp_ns: int
    images: dict[str, bytes]  # camera -> JPEG bytes
    image_times_ns: dict[str, int]
    cameras: dict[str, CameraCalibration]
    ego_pose: Pose  # base_link in map
    boxes: tuple[Box3D, ...] | None  # annotations; None when this keyframe is not labelled
    gt_boxes: tuple[Box3D, ...] | None = None  # ground truth of every object (simulated data only)
    gt_masks: dict[str, bytes] | None = None  # camera -> 16-bit PNG, pixel = track id, 0 = none
    lane_map: LaneMap | None = None  # the sequence's map as of this keyframe, where it has one

    def image(self, camera: str) -> np.ndarray:
        """Decoded BGR image (H, W, 3) of one camera."""
        img = cv2.imdecode(np.frombuffer(self.images[camera], np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"keyframe {self.index}: image of {camera} is not a decodable JPEG")
        return img

    def mask(self, camera: str) -> np.ndarray:
        """Decoded instance-id mask (H, W) uint16 of one camera (ground truth only)."""
        if not self.gt_masks or camera not in self.gt_masks:
            raise KeyError(f"keyframe {self.index} has no ground-truth mask for {camera}")
        m = cv2.imdecode(np.frombuffer(self.gt_masks[camera], np.uint8), cv2.IMREAD_UNCHANGED)
        if m is None or m.dtype != np.uint16:
            raise ValueError(f"keyframe {self.index}: mask of {camera} is not a 16-bit PNG")
        return m
