"""Run the recorder from the configuration: sources in threads, the writer loop, a clean stop.

`edge-omen record` runs this alone; the daemon embeds the same pieces. Start-up first reconciles the
store, so a recording torn by a crash or power cut is recovered and catalogued (with what was lost)
before anything new is written.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from ..config import CameraConfig, Config
from ..errors import ConfigError, EdgeOmenError
from ..geometry import camera_rotation, make_transform
from ..sequence.records import CameraCalibration, CanFrame, Pose
from ..store.reconcile import ReconcileReport, reconcile
from ..store.store import Store
from .camera import make_camera
from .can_bus import make_can_source
from .gnss import NmeaSource
from .odometry import OdometryPose
from .pause import ParkPause
from .recorder import Recorder, RecorderSettings
from .vehicle_state import VehicleState, VehicleStateDecoder

log = logging.getLogger("edge_omen.record")


class Source(Protocol):
    def run(self, stop: threading.Event) -> None: ...


@dataclass
class Session:
    """Everything one recording run is made of (the daemon reads `state` for its parked rule)."""

    store: Store
    recorder: Recorder
    sources: dict[str, Source]
    startup: ReconcileReport
    decoder: VehicleStateDecoder | None = None

    @property
    def vehicle_state(self) -> VehicleState | None:
        return None if self.decoder is None else self.decoder.state


def calibration(c: CameraConfig) -> CameraCalibration:
    ext = make_transform(camera_rotation(math.radians(c.yaw_deg), math.radians(c.pitch_down_deg)), c.translation)
    return CameraCalibration(name=c.name, width=c.width, height=c.height, K=tuple(c.K), extrinsic=Pose.from_matrix(ext))


def settings(cfg: Config, **over: object) -> RecorderSettings:
    r, q = cfg.record, cfg.sequence
    base = RecorderSettings(vehicle=r.vehicle, source="sim" if r.source == "sim" else "drive",
                            keyframe_hz=q.keyframe_hz, frame_hz=r.frame_hz, duration_s=q.duration_s, gap_s=r.gap_s,
                            flush_interval_s=q.flush_interval_s, chunk_bytes=q.chunk_bytes, compression=r.compression,
                            camera_queue_frames=r.camera_queue_frames, can_queue_frames=r.can_queue_frames,
                            pose_source=cfg.pose.source)
    return RecorderSettings(**{**base.__dict__, **over})  # type: ignore[arg-type]


def _adoption_log(every_s: float = 10.0) -> Callable[[int, int], None]:
    """A rebuilt catalog reads and hashes every sequence before recording starts: say how far it is
    (journald has no progress bar), at most every `every_s`, and when it is done."""
    last = [time.monotonic()]

    def tell(done: int, total: int) -> None:
        if done == total or time.monotonic() - last[0] >= every_s:
            log.warning("event=store_adopting files=%d of=%d", done, total)
            last[0] = time.monotonic()
    return tell


def open_session(cfg: Config, store: Store | None = None) -> Session:
    store = store or Store.from_config(cfg, rebuild_damaged_catalog=True)
    store.hold_recording_lock()
    startup = reconcile(store, on_adopt=_adoption_log())
    for r in startup.recovered:
        log.warning("event=recovered_torn_recording id=%s keyframes=%d lost=%s", r["id"], r["keyframes"], r["lost"])
    if cfg.record.source == "sim":
        from .sim_source import sim_session  # the simulated vehicle: cameras, CAN and pose in one

        return sim_session(cfg, store, startup)
    if not cfg.record.cameras:
        raise ConfigError("record.source = 'sensors' but no [[record.cameras]] are configured",
                          "add a [[record.cameras]] table per camera (deploy/configs/vehicle.toml shows one)")
    cams = [calibration(c) for c in cfg.record.cameras]
    recorder = Recorder(store, cams, settings(cfg))
    sources: dict[str, Source] = {c.name: make_camera(c, recorder.submit_frame) for c in cfg.record.cameras}
    decoder = VehicleStateDecoder(cfg.can)
    odometry = OdometryPose(recorder.submit_pose) if cfg.pose.source == "odometry" else None
    pause = ParkPause(recorder, cfg.record.while_parked)

    def on_can(frame: CanFrame) -> None:
        recorder.submit_can(frame)
        state = decoder.feed(frame)
        pause.feed(state)
        if state is not None and odometry is not None:
            odometry.feed(state)

    sources["can"] = make_can_source(cfg.can, on_can)
    if cfg.pose.source == "gnss":
        sources["gnss"] = NmeaSource(cfg.pose.nmea, recorder.submit_pose)
    elif cfg.pose.source == "sim":
        raise ConfigError("pose.source = 'sim' needs record.source = 'sim'", "set pose.source to odometry or gnss")
    return Session(store, recorder, sources, startup, decoder)


def run_session(session: Session, stop: threading.Event, duration_s: float | None = None,
                on_source_error: Callable[[str, Exception], None] | None = None) -> None:
    """Run every source in its own thread and the writer here, until `stop` (or `duration_s`)."""
    def guarded(name: str, src: Source) -> None:
        try:
            src.run(stop)
        except EdgeOmenError as e:
            log.error("event=source_failed source=%s error=%s", name, e)
            if on_source_error is not None:
                on_source_error(name, e)
        except Exception as e:  # the loop boundary of a source thread
            log.exception("event=source_crashed source=%s", name)
            if on_source_error is not None:
                on_source_error(name, e)

    threads = [threading.Thread(target=guarded, args=(n, s), name=f"source-{n}", daemon=True)
               for n, s in session.sources.items()]
    for t in threads:
        t.start()
    timer = None
    if duration_s is not None:
        timer = threading.Timer(duration_s, stop.set)
        timer.daemon = True
        timer.start()
    try:
        session.recorder.run(stop)
    finally:
        stop.set()
        if timer is not None:
            timer.cancel()
        deadline = time.monotonic() + 5.0
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
        session.recorder.close()
