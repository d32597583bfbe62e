"""Choose keyframes from free-running cameras: per tick, each camera's frame nearest to it.

Keyframe ticks are every `period_ns` from the first frame. A camera is decided for a tick once it has
delivered a frame at or after the tick: its nearest frame is then that one or the one before. A tick
is emitted when every camera is decided and an ego pose at or after the tick is known (the pose at
the tick is interpolated). A camera whose nearest frame is more than half a period away leaves the
keyframe incomplete, and it is skipped (counted), as is a tick the pose source never reaches.

Frames are written as they arrive when `frame_period_ns` asks for more frames than keyframes;
otherwise only the frames chosen for keyframes are written.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..geometry import matrix_to_quat, quat_to_matrix
from ..sequence.records import Pose
from .samples import CameraFrame, PoseSample

POSE_WAIT_NS = 1_000_000_000  # give up on a tick's pose when the cameras are this far past it


@dataclass
class Emit:
    """What the writer must write, in this order: images, then (for a keyframe) the pose and marker."""

    images: list[CameraFrame] = field(default_factory=list)
    keyframe_ns: int | None = None
    image_times: dict[str, int] = field(default_factory=dict)
    pose: Pose | None = None


@dataclass
class _Camera:
    queue: deque[CameraFrame] = field(default_factory=deque)
    prev: CameraFrame | None = None  # latest frame before the current tick
    last_written_ns: int | None = None
    written: set[int] = field(default_factory=set)  # times of frames already written (write-through mode)
    used: set[int] = field(default_factory=set)  # times already used by a keyframe
    last_seen_ns: int | None = None


class KeyframeSelector:
    def __init__(self, cameras: tuple[str, ...], period_ns: int, frame_period_ns: int, stall_ns: int) -> None:
        self.cameras = {c: _Camera() for c in cameras}
        self.stall_ns = stall_ns  # a camera silent this long behind the others no longer holds ticks back
        self.newest_ns: int | None = None
        self.period = period_ns
        self.frame_period = frame_period_ns
        self.write_through = frame_period_ns < period_ns
        self.tick: int | None = None
        self.poses: deque[PoseSample] = deque(maxlen=512)
        self.incomplete = 0
        self.no_pose = 0

    def add_pose(self, s: PoseSample) -> None:
        self.poses.append(s)

    def add_frame(self, f: CameraFrame) -> Emit:
        cam = self.cameras[f.camera]
        if self.tick is None:
            self.tick = f.t_ns
        cam.last_seen_ns = f.t_ns
        self.newest_ns = f.t_ns if self.newest_ns is None else max(self.newest_ns, f.t_ns)
        out = Emit()
        if self.write_through and (cam.last_written_ns is None or f.t_ns - cam.last_written_ns >= self.frame_period * 0.9):
            out.images.append(f)
            cam.last_written_ns = f.t_ns
            cam.written.add(f.t_ns)
        if not self.write_through or f.t_ns in cam.written:
            cam.queue.append(f)
        return out

    def poll(self) -> list[Emit]:
        """Every keyframe that can be decided now, in order."""
        out: list[Emit] = []
        while self.tick is not None:
            chosen = {}
            for name, cam in self.cameras.items():
                while cam.queue and cam.queue[0].t_ns < self.tick:
                    cam.prev = cam.queue.popleft()
                if not cam.queue:
                    if self.stalled(name):
                        chosen[name] = None
                        continue
                    return out  # this camera has not reached the tick yet
                cands = [c for c in (cam.prev, cam.queue[0]) if c is not None and c.t_ns not in cam.used]
                best = min(cands, key=lambda c: abs(c.t_ns - self.tick), default=None)
                chosen[name] = best if best is not None and abs(best.t_ns - self.tick) <= self.period // 2 else None
            pose = self._pose_at(self.tick)
            if pose is None:
                if (self.newest_ns or 0) - self.tick < POSE_WAIT_NS:
                    return out  # the pose source may still catch up
                self.no_pose += 1
            elif any(v is None for v in chosen.values()):
                self.incomplete += 1
            else:
                e = Emit(keyframe_ns=self.tick, pose=pose)
                for name, frame in sorted(chosen.items(), key=lambda kv: kv[1].t_ns):
                    cam = self.cameras[name]
                    if frame.t_ns not in cam.written:
                        e.images.append(frame)
                        cam.written.add(frame.t_ns)
                    cam.used.add(frame.t_ns)
                    e.image_times[name] = frame.t_ns
                out.append(e)
            self.tick += self.period
            for cam in self.cameras.values():  # forget what no later tick can use
                cam.written = {t for t in cam.written if t >= self.tick - self.period}
                cam.used = {t for t in cam.used if t >= self.tick - self.period}
        return out

    def stalled(self, camera: str) -> bool:
        cam = self.cameras[camera]
        last = cam.last_seen_ns if cam.last_seen_ns is not None else self.tick
        return self.newest_ns is not None and last is not None and self.newest_ns - last > self.stall_ns

    def _pose_at(self, t: int) -> Pose | None:
        before = next((s for s in reversed(self.poses) if s.t_ns <= t), None)
        after = next((s for s in self.poses if s.t_ns >= t), None)
        if before is None or after is None:
            return None
        if after.t_ns == before.t_ns:
            return before.pose
        return interpolate(before.pose, after.pose, (t - before.t_ns) / (after.t_ns - before.t_ns))


def interpolate(a: Pose, b: Pose, w: float) -> Pose:
    """Linear in translation, spherical in rotation."""
    ta, tb = np.array(a.translation), np.array(b.translation)
    qa, qb = np.array(a.rotation), np.array(b.rotation)
    if float(qa @ qb) < 0:
        qb = -qb
    dot = min(1.0, float(qa @ qb))
    theta = math.acos(dot)
    if theta < 1e-9:
        q = qa
    else:
        q = (math.sin((1 - w) * theta) * qa + math.sin(w * theta) * qb) / math.sin(theta)
    q = matrix_to_quat(quat_to_matrix(q))
    t = ta + w * (tb - ta)
    return Pose((float(t[0]), float(t[1]), float(t[2])), q)
