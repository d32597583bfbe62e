"""Camera rigs and generation presets.

The surround rig copies nuScenes' placement (positions relative to the rear axle, yaw of each camera,
70° lenses and a 110° rear lens). Resolution is the preset's: 96×256 per camera by default, the size
spec/model.md measured the compact model at (~60 ms per training sample on 2 cores for 6 cameras); at
that size a 1.75 m pedestrian 50 m away is 6 px tall in a 70° camera (docs/sim.md has the table).
Cameras are tilted down a little so the short vertical field of view still shows the near road.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .. import geometry
from ..errors import UsageError
from ..sequence.records import CameraCalibration, Pose

DEFAULT_PRESET = "surround"


@dataclass(frozen=True)
class CameraSpec:
    name: str
    x: float  # position of the optical centre in base_link (m)
    y: float
    z: float
    yaw_deg: float  # where it looks, counter-clockwise from straight ahead
    hfov_deg: float
    pitch_down_deg: float = 4.0


@dataclass(frozen=True)
class Preset:
    name: str
    cameras: tuple[CameraSpec, ...]
    width: int
    height: int
    keyframes: int  # per sequence, at `keyframe_hz`
    description: str
    keyframe_hz: float = 2.0
    jpeg_quality: int = 88

    def calibrations(self) -> list[CameraCalibration]:
        out = []
        for c in self.cameras:
            f = self.width / (2.0 * math.tan(math.radians(c.hfov_deg) / 2.0))
            k = (f, 0.0, self.width / 2.0, 0.0, f, self.height / 2.0, 0.0, 0.0, 1.0)
            rot = geometry.camera_rotation(math.radians(c.yaw_deg), math.radians(c.pitch_down_deg))
            ext = Pose.from_matrix(geometry.make_transform(rot, (c.x, c.y, c.z)))
            out.append(CameraCalibration(name=c.name, width=self.width, height=self.height, K=k, extrinsic=ext))
        return out

    @property
    def duration_s(self) -> float:
        return self.keyframes / self.keyframe_hz


SURROUND = (
    CameraSpec("CAM_FRONT", 1.70, 0.02, 1.51, 0.0, 70.0),
    CameraSpec("CAM_FRONT_RIGHT", 1.55, -0.49, 1.50, -55.0, 70.0),
    CameraSpec("CAM_BACK_RIGHT", 1.04, -0.48, 1.57, -110.0, 70.0),
    CameraSpec("CAM_BACK", 0.02, 0.0, 1.59, 180.0, 110.0),
    CameraSpec("CAM_BACK_LEFT", 1.04, 0.48, 1.56, 110.0, 70.0),
    CameraSpec("CAM_FRONT_LEFT", 1.52, 0.49, 1.51, 55.0, 70.0),
)

PRESETS: dict[str, Preset] = {p.name: p for p in (
    Preset("surround", SURROUND, 256, 96, 40,
           "six cameras, nuScenes placement and lenses, 96x256 each, 40 keyframes (20 s) at 2 Hz"),
    Preset("front", (SURROUND[0],), 352, 128, 40,
           "one front camera (the paper's real-vehicle set-up), 128x352, 40 keyframes at 2 Hz"),
    Preset("tiny", (SURROUND[0], SURROUND[3]), 128, 48, 6,
           "tests: front and back cameras at 48x128, 6 keyframes"),
)}


def preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise UsageError(f"unknown sim preset {name!r}", f"choose one of: {', '.join(PRESETS)}") from None
