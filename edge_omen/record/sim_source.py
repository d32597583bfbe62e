"""The simulated vehicle as a live source: its cameras, CAN bus and pose, in real time or faster.

One thread steps a simulated world at the sim's tick, hands CAN frames and poses to the recorder as
they happen, and renders the cameras at the recorder's frame rate. A drive lasts `segment_s` (or what
`sim.scenario` scripts: "drive:60,parked:900,drive:60"); then a new world is sampled after a pause
longer than the recorder's gap, so each drive is its own sequence. While the recorder is paused (in
park) the cameras are not rendered (their frames would only be let go) and only the ego moves: unseen
traffic is not simulated; and time may run at `sim.parked_speed` instead of `sim.speed`. Each world's
map (its lanes and walkways) goes to the recorder as the world begins, so live drives carry /map as
generated sequences do. The bus of a
parked car still talks at its own rate, so at 20 times real time the parked sim decoded 20 times the
CAN a parked car sends, and took most of a core from the step it was parked for.
Vehicle state reaches the daemon the way a real vehicle's does: decoded from the CAN frames.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace

import cv2
import numpy as np

from ..config import Config, scenario_items
from ..errors import OutputError
from ..sequence.records import CanFrame, LaneMap, Pose
from ..sim import SIM_VERSION
from ..sim.generate import TICK_NS
from ..sim.render import Renderer
from ..sim.rig import preset as sim_preset
from ..sim.roads import lane_map
from ..sim.scene import SceneOptions, sample_world
from ..sim.vehicle_can import VehicleCan
from ..store.reconcile import ReconcileReport
from ..store.store import Store
from .recorder import Recorder
from .samples import CameraFrame, PoseSample

SEED_DOMAIN = 0x5EED  # live worlds never repeat a generated dataset's worlds


class SimulatedVehicle:
    def __init__(self, cfg: Config, on_frame: Callable[[CameraFrame], object], on_can: Callable[[CanFrame], object],
                 on_pose: Callable[[PoseSample], object], clock: Callable[[], int] = time.time_ns,
                 wants_frames: Callable[[], bool] = lambda: True,
                 on_map: Callable[[int, LaneMap], object] = lambda t_ns, m: None) -> None:
        self.cfg = cfg
        self.on_map = on_map
        self.wants_frames = wants_frames  # False while the recorder is paused: rendering is the sim's cost
        self.preset = sim_preset(cfg.sim.preset)
        self.on_frame, self.on_can, self.on_pose = on_frame, on_can, on_pose
        self.clock = clock
        self.segments = 0
        self.frames = 0
        self.plan = "sampled"  # what the current segment is doing
        self._skip = threading.Event()

    def next_segment(self) -> None:
        """End the current drive (or parked spell) now and go on with the next: a scenario's cue."""
        self._skip.set()

    def _segments(self) -> Iterator[tuple[str | None, float]]:
        sim = self.cfg.sim
        items = scenario_items(sim.scenario)
        if not items:
            while True:
                yield (None if sim.plan == "sampled" else sim.plan), sim.segment_s
        yield from items
        while True:
            yield items[-1]

    def run(self, stop: threading.Event) -> None:
        sim = self.cfg.sim
        frame_ticks = max(1, round(1e9 / self.cfg.record.frame_hz / TICK_NS))
        t_ns = self.clock()
        wall0, sim0, speed = time.monotonic(), t_ns, sim.speed
        for index, (plan, seconds) in enumerate(self._segments()):
            if stop.is_set():
                return
            self.plan = plan or "sampled"
            self._skip.clear()
            rng = np.random.default_rng([SEED_DOMAIN, sim.seed, index])
            world_rng, render_rng, can_rng = (np.random.default_rng(rng.integers(2**63)) for _ in range(3))
            options = SceneOptions(duration_s=seconds, ego_plan=plan)  # type: ignore[arg-type]
            world = sample_world(world_rng, options)
            renderer = Renderer(world.scene, self.preset.calibrations(), render_rng)
            can = VehicleCan(can_rng)
            self.on_map(t_ns, lane_map(world.scene.roadmap))
            while world.t < options.warmup_s - 1e-9:
                world.step(TICK_NS / 1e9)
            prev = world.ego.snapshot(world.t)
            ticks = int(seconds * 1e9 // TICK_NS)
            for k in range(ticks):
                if stop.is_set():
                    return
                if self._skip.is_set():
                    break
                seen = self.wants_frames()
                world.step(TICK_NS / 1e9, traffic=seen)
                cur = world.ego.snapshot(world.t)
                for f in can.frames(t_ns, t_ns + TICK_NS, prev, cur):
                    self.on_can(f)
                t_ns += TICK_NS
                self.on_pose(PoseSample(t_ns, Pose.from_xy_yaw(cur.x, cur.y, cur.yaw), "sim"))
                prev = cur
                if k % frame_ticks == 0 and seen:
                    self._render(renderer, world.state(), t_ns)
                # pace: simulated time runs `speed` times faster than the wall clock
                now_speed = sim.speed if seen or not sim.parked_speed else sim.parked_speed
                if now_speed != speed:  # the clock's pace changes from here on
                    wall0, sim0, speed = time.monotonic(), t_ns, now_speed
                ahead = (t_ns - sim0) / 1e9 / speed - (time.monotonic() - wall0)
                if ahead > 0:
                    stop.wait(ahead)
            self.segments += 1
            t_ns += int((self.cfg.record.gap_s + 1.0) * 1e9)  # a pause between worlds: a new sequence

    def _render(self, renderer: Renderer, state: object, t_ns: int) -> None:
        frame = renderer.render(state)  # type: ignore[arg-type]
        for name, img in frame.images.items():
            ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.preset.jpeg_quality])
            if not ok:
                raise OutputError(f"could not encode the simulated {name} image")
            self.on_frame(CameraFrame(name, t_ns, jpg.tobytes()))
            self.frames += 1


def sim_session(cfg: Config, store: Store, startup: ReconcileReport):  # type: ignore[no-untyped-def]
    from .pause import ParkPause
    from .run import Session, settings
    from .vehicle_state import VehicleStateDecoder

    cams = sim_preset(cfg.sim.preset).calibrations()
    recorder = Recorder(store, cams, settings(cfg, source="sim", pose_source="sim", sim_version=SIM_VERSION,
                                              keyframe_hz=sim_preset(cfg.sim.preset).keyframe_hz))
    decoder = VehicleStateDecoder(replace(cfg.can, dbc=""))

    pause = ParkPause(recorder, cfg.record.while_parked)

    def on_can(frame: CanFrame) -> None:
        recorder.submit_can(frame)
        pause.feed(decoder.feed(frame))

    vehicle = SimulatedVehicle(cfg, recorder.submit_frame, on_can, recorder.submit_pose,
                               wants_frames=lambda: not recorder.paused, on_map=recorder.submit_map)
    return Session(store, recorder, {"sim": vehicle}, startup, decoder)
