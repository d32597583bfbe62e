"""Simulated-world generation speed on one core, and bytes per keyframe, for a preset (default: surround).

Prints ONE JSON line. Throughput is keyframes per CPU-second of this process (OpenCV limited to one
thread), which is what one core gives whatever else the machine runs; wall-clock rates are printed too.
Measured side by side in one run on the same sequences:
  full      world + rendering + JPEG/PNG encoding + CAN + writing the MCAP file (generate_sequence)
  render    world + rendering only (no encoding, no file)
  world     sampling and stepping the world only
so `render_share` and `world_share` say where the time goes.

    .venv/bin/python bench/sim_generate.py [--preset surround] [--sequences 3] [--keyframes 20]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2

from edge_omen.sim import SIM_VERSION
from edge_omen.sim.generate import TICK_NS, DatasetSpec, _in_range, generate_sequence, rngs
from edge_omen.sim.render import Renderer
from edge_omen.sim.rig import preset
from edge_omen.sim.scene import sample_world

SEED = 2024


def _clock() -> tuple[float, float]:
    return time.process_time(), time.perf_counter()


def _world_and_render(spec: DatasetSpec, index: int, keyframes: int, render: bool) -> None:
    """The generator's loop without any encoding or writing."""
    world_rng, render_rng, _ = rngs(spec.seed, index)
    options = replace(spec.options, only=spec.only, duration_s=keyframes / spec.preset.keyframe_hz)
    world = sample_world(world_rng, options)
    renderer = Renderer(world.scene, spec.preset.calibrations(), render_rng) if render else None
    tick = TICK_NS / 1e9
    while world.t < options.warmup_s - 1e-9:
        world.step(tick)
    ticks = int(round(1e9 / spec.preset.keyframe_hz)) // TICK_NS
    for k in range(keyframes):
        if k:
            for _ in range(ticks):
                world.step(tick)
        if renderer is not None:
            state = world.state()
            renderer.render(state, mask_ids=_in_range(state))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="surround")
    ap.add_argument("--sequences", type=int, default=3)
    ap.add_argument("--keyframes", type=int, default=20)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    rig = preset(args.preset)
    spec = DatasetSpec(Path("."), args.sequences, SEED, rig, keyframes=args.keyframes)
    cpu = {"full": 0.0, "render": 0.0, "world": 0.0}
    wall = dict(cpu)
    size = 0
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.sequences):
            c0, w0 = _clock()
            s = generate_sequence(Path(tmp) / f"{i}.mcap", spec, i)
            c1, w1 = _clock()
            _world_and_render(spec, i, args.keyframes, render=True)
            c2, w2 = _clock()
            _world_and_render(spec, i, args.keyframes, render=False)
            c3, w3 = _clock()
            cpu["full"] += c1 - c0
            cpu["render"] += c2 - c1
            cpu["world"] += c3 - c2
            wall["full"] += w1 - w0
            wall["render"] += w2 - w1
            wall["world"] += w3 - w2
            size += s.bytes
    keyframes = args.sequences * args.keyframes
    result = {
        "bench": "sim_generate", "sim_version": SIM_VERSION, "preset": rig.name, "cameras": len(rig.cameras),
        "image": f"{rig.height}x{rig.width}", "sequences": args.sequences, "keyframes": keyframes,
        "keyframes_per_cpu_s": round(keyframes / cpu["full"], 2),
        "keyframes_per_wall_s": round(keyframes / wall["full"], 2),
        "render_only_keyframes_per_cpu_s": round(keyframes / cpu["render"], 2),
        "render_share": round(cpu["render"] / cpu["full"], 3),
        "world_share": round(cpu["world"] / cpu["full"], 3),
        "bytes_per_keyframe": round(size / keyframes),
        "seconds_per_sequence_cpu": round(cpu["full"] / args.sequences, 3),
        "cpu_count": os.cpu_count(), "load_1min": round(os.getloadavg()[0], 2),
    }
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
