"""What recording a parked vehicle costs the step that trains beside it: training throughput alone, beside
`edge-omen record` of the simulated vehicle standing in park with `record.while_parked = true` (it records
and renders its cameras), and with the default (recording paused in park, edge_omen/record/pause.py).
Prints ONE JSON line.

The trainer child is bench/thread_count.py's (the shipped base model at batch 2, SCHED_IDLE and nice 19, as
the trainer unit runs it, `--threads auto` as the daemon does), counting optimiser steps for `--seconds`
after `--settle`. The recorder runs the simulated surround rig at `--speed` simulated seconds per second (the
quick demo's 4). The conditions alternate for `--rounds` rounds; medians are printed.

    .venv/bin/python bench/parked_training.py [--seconds 30] [--settle 30] [--rounds 2] [--speed 4]  # ~8 min
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.thread_count import _start_child  # noqa: E402

CONDITIONS = ("alone", "recording_in_park", "paused_in_park")


def recorder(store: Path, speed: float, while_parked: bool) -> subprocess.Popen:
    sets = [f"store.root={store}", f"paths.state_dir={store.parent}", f"sim.speed={speed:g}",
            "sim.scenario=parked:36000", "sequence.duration_s=10", f"record.while_parked={str(while_parked).lower()}"]
    cmd = [sys.executable, "-m", "edge_omen", *[a for s in sets for a in ("--set", s)], "record", "--json"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def run(condition: str, args: argparse.Namespace, work: Path) -> dict:
    rec = None
    if condition != "alone":
        rec = recorder(work / condition / "store", args.speed, condition == "recording_in_park")
        time.sleep(5)  # past its start-up, recording (or paused)
    try:
        res = subprocess.run([sys.executable, str(ROOT / "bench" / "thread_count.py"), "--child", "auto",
                              "--settle", str(args.settle), "--seconds", str(args.seconds)],
                             capture_output=True, text=True, check=True, preexec_fn=_start_child(None))
    finally:
        stats = None
        if rec is not None:
            rec.send_signal(2)  # SIGINT: it finishes its sequence and prints its summary
            out, _ = rec.communicate(timeout=60)
            stats = json.loads(out)["stats"]
    r = json.loads(res.stdout.strip().splitlines()[-1])
    if stats is not None:
        r["recorded_keyframes"] = stats["keyframes"]
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="counted training per condition")
    ap.add_argument("--settle", type=float, default=30.0, help="training before counting starts (auto threads)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--speed", type=float, default=4.0, help="the simulated vehicle's speed-up")
    args = ap.parse_args()
    out: dict = {"bench": "parked_training", "model": "shipped base car model", "batch_size": 2,
                 "threads": "auto", "priority": "SCHED_IDLE, nice 19", "sim_speed": args.speed,
                 "cpus": len(os.sched_getaffinity(0)), "rounds": args.rounds, "seconds": args.seconds}
    rates: dict[str, list[float]] = {c: [] for c in CONDITIONS}
    with tempfile.TemporaryDirectory(prefix="edge-omen-parked-") as tmp:
        for _ in range(args.rounds):
            for c in CONDITIONS:
                r = run(c, args, Path(tmp))
                rates[c].append(r["steps_per_s"])
                out.setdefault(f"{c}_threads_at_end", []).append(r["threads_at_end"])
                if "recorded_keyframes" in r:
                    out.setdefault(f"{c}_recorded_keyframes", []).append(r["recorded_keyframes"])
    for c, values in rates.items():
        out[f"{c}_steps_per_s"] = round(statistics.median(values), 3)
    for c in CONDITIONS[1:]:
        out[f"{c}_vs_alone"] = round(out[f"{c}_steps_per_s"] / out["alone_steps_per_s"], 3)
    out["paused_vs_recording"] = round(out["paused_in_park_steps_per_s"] / out["recording_in_park_steps_per_s"], 3)
    out["load_avg_1m"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
