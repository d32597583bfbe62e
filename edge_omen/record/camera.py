"""Camera sources: OpenCV VideoCapture (V4L2 device, video file, RTSP) and a spool directory.

PyPI's OpenCV has FFmpeg but no GStreamer. From a V4L2 device that offers MJPG, JPEG bytes are taken
as they come (no decode, no re-encode); otherwise frames are encoded here. An existing camera stack
can instead drop encoded frames into a spool directory (written under a temporary name, then renamed
to `<timestamp_ns>.jpg`).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from ..config import CameraConfig
from ..errors import BadInput, Unavailable
from .samples import CameraFrame

log = logging.getLogger("edge_omen.record.camera")

SPOOL_POLL_S = 0.02


def open_capture(source: str) -> tuple[cv2.VideoCapture, bool]:
    """(capture, is_device) for "v4l2:/dev/videoN", "file:PATH" or an rtsp://, http:// URL."""
    if source.startswith("v4l2:"):
        return cv2.VideoCapture(source[5:], cv2.CAP_V4L2), True
    if source.startswith("file:"):
        path = source[5:]
        if not os.path.exists(path):
            raise BadInput(f"camera source file not found: {path}")
        return cv2.VideoCapture(path, cv2.CAP_FFMPEG), False
    if source.startswith(("rtsp://", "http://", "https://")):
        return cv2.VideoCapture(source, cv2.CAP_FFMPEG), False
    raise BadInput(f"camera source {source!r} is not v4l2:DEVICE, file:PATH, rtsp://URL or spool:DIR")


class OpenCVCamera:
    def __init__(self, cfg: CameraConfig, sink: Callable[[CameraFrame], object],
                 clock: Callable[[], int] = time.time_ns, pace: bool = True) -> None:
        self.cfg = cfg
        self.sink = sink
        self.clock = clock
        self.pace = pace  # files: deliver at the configured rate, as a live camera would
        self.frames = 0
        self.passthrough = False

    def run(self, stop: threading.Event) -> None:
        cap, is_device = open_capture(self.cfg.source)
        if not cap.isOpened():
            raise Unavailable(f"camera {self.cfg.name}: cannot open {self.cfg.source}")
        try:
            if is_device:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.cfg.width)
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.cfg.height)
                cap.set(cv2.CAP_PROP_FPS, self.cfg.fps)
                if self.cfg.mjpeg:
                    cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
                    cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
            period = 1.0 / self.cfg.fps
            next_t = time.monotonic()
            while not stop.is_set():
                ok, frame = cap.read()
                if not ok:
                    log.info("event=camera_ended camera=%s frames=%d", self.cfg.name, self.frames)
                    return
                t_ns = self.clock()
                self.sink(CameraFrame(self.cfg.name, t_ns, self._jpeg(frame)))
                self.frames += 1
                if self.pace and not is_device:
                    next_t += period
                    stop.wait(max(0.0, next_t - time.monotonic()))
        finally:
            cap.release()

    def _jpeg(self, frame: np.ndarray) -> bytes:
        if frame.ndim == 2 and frame.shape[0] == 1 and frame[0, :2].tobytes() == b"\xff\xd8":
            self.passthrough = True
            return frame.tobytes()  # MJPG straight from the device
        if frame.shape[1] != self.cfg.width or frame.shape[0] != self.cfg.height:
            frame = cv2.resize(frame, (self.cfg.width, self.cfg.height), interpolation=cv2.INTER_AREA)
        ok, jpg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
        if not ok:
            raise BadInput(f"camera {self.cfg.name}: frame could not be encoded as JPEG")
        return jpg.tobytes()


class SpoolCamera:
    """Takes `<timestamp_ns>.jpg` files from a directory in time order and deletes them once taken."""

    def __init__(self, cfg: CameraConfig, sink: Callable[[CameraFrame], object]) -> None:
        if not cfg.source.startswith("spool:"):
            raise BadInput(f"camera {cfg.name}: {cfg.source!r} is not a spool:DIR source")
        self.cfg = cfg
        self.dir = Path(cfg.source[6:])
        self.sink = sink
        self.frames = 0
        self.rejected = 0

    def run(self, stop: threading.Event) -> None:
        if not self.dir.is_dir():
            raise Unavailable(f"camera {self.cfg.name}: spool directory {self.dir} does not exist")
        while not stop.is_set():
            if not self.poll():
                stop.wait(SPOOL_POLL_S)

    def poll(self) -> int:
        names = sorted((p for p in self.dir.iterdir() if p.suffix == ".jpg" and not p.name.startswith(".")),
                       key=lambda p: (len(p.stem), p.stem))
        for p in names:
            data = p.read_bytes()
            if not p.stem.isdigit() or data[:2] != b"\xff\xd8":
                self.rejected += 1
                log.warning("event=spool_rejected camera=%s file=%s reason=%s", self.cfg.name, p.name,
                            "name is not <timestamp_ns>.jpg" if not p.stem.isdigit() else "not a JPEG")
            else:
                self.sink(CameraFrame(self.cfg.name, int(p.stem), data))
                self.frames += 1
            p.unlink()
        return len(names)


def make_camera(cfg: CameraConfig, sink: Callable[[CameraFrame], object]) -> OpenCVCamera | SpoolCamera:
    return SpoolCamera(cfg, sink) if cfg.source.startswith("spool:") else OpenCVCamera(cfg, sink)
