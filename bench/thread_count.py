"""Training throughput with a fixed thread count against the adaptive one (edge_omen/train/threads.py), on
the machine alone, beside one process that keeps a core busy, and under a cgroup CPU quota of one core
(systemd's CPUQuota=100%; where this machine lets the bench make a cgroup). Prints ONE JSON line.

The trainer child runs as the vehicle runs it (SCHED_IDLE, nice 19: systemd/edge-omen-trainer.service) and
trains the shipped base model at batch 2 (forward, losses, backward, AdamW) on random images, then counts
optimiser steps for `--seconds`. Before counting, the auto setting trains for `--settle` seconds (the
adaptive count needs two 5 s windows to move); a fixed count has nothing to settle and only warms up for
`--warmup` seconds (the first steps allocate). Settings: 2 threads, 1 thread, 2 threads with
OMP_WAIT_POLICY=PASSIVE (OpenMP's own answer to oversubscription), and auto, one after another in each
condition, for `--rounds` rounds; the medians over rounds are printed.

    .venv/bin/python bench/thread_count.py [--seconds 20] [--settle 30] [--warmup 5] [--rounds 2]  # ~14 min
        [--conditions alone,one_core_busy,quota_one_core]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HOG = "while True: pass\n"
CONDITIONS = ("alone", "one_core_busy", "quota_one_core")
SETTINGS = {"fixed_2": ("2", {}), "fixed_1": ("1", {}), "passive_2": ("2", {"OMP_WAIT_POLICY": "PASSIVE"}),
            "auto": ("auto", {})}


def child(threads: str, settle: float, seconds: float) -> dict:
    sys.path.insert(0, str(ROOT))
    import torch

    from bench.model_speed import train_step
    from edge_omen.model import load_checkpoint, shipped
    from edge_omen.train.threads import ThreadTuner, use_threads

    tuner = ThreadTuner(torch.get_num_threads()) if use_threads(0 if threads == "auto" else int(threads)) else None
    model, _, _ = load_checkpoint(shipped.base_model_path())
    model = model.float().train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5, weight_decay=1e-3, fused=True)
    state, i, counted, t0, start = None, 0, 0, None, time.monotonic()
    while True:
        state = train_step(model, opt, state, i, 2)
        i += 1
        if tuner is not None:
            tuner.poll()
        now = time.monotonic()
        if t0 is None and now - start >= settle:
            t0 = now
        elif t0 is not None:
            counted += 1
            if now - t0 >= seconds:
                break
    return {"steps_per_s": counted / (time.monotonic() - t0), "threads_at_end": torch.get_num_threads(),
            "changes_s": [c.at_s for c in tuner.changes] if tuner else []}


def _cpu_controller() -> tuple[Path, bool] | None:
    """A cgroup directory this process may make children in with the cpu controller: (dir, is v2)."""
    v2 = Path("/sys/fs/cgroup")
    control = v2 / "cgroup.subtree_control"
    if control.exists() and "cpu" in control.read_text().split():
        return (v2, True) if os.access(v2, os.W_OK) else None
    v1 = Path("/sys/fs/cgroup/cpu")
    return (v1, False) if (v1 / "cpu.cfs_quota_us").exists() and os.access(v1, os.W_OK) else None


@contextlib.contextmanager
def one_core_quota() -> Iterator[Path]:
    """A fresh cgroup limited to one core's CPU time per 100 ms period; its cgroup.procs to join it."""
    found = _cpu_controller()
    if found is None:
        raise RuntimeError("no writable cgroup cpu controller")
    parent, v2 = found
    group = parent / f"edge-omen-bench-{uuid.uuid4().hex[:8]}"
    group.mkdir()
    try:
        if v2:
            (group / "cpu.max").write_text("100000 100000")
        else:
            (group / "cpu.cfs_period_us").write_text("100000")
            (group / "cpu.cfs_quota_us").write_text("100000")
        yield group / "cgroup.procs"
    finally:
        group.rmdir()


def _start_child(procs: Path | None):
    """The child's preexec: into the quota's cgroup first (if any), then the trainer unit's priority."""
    def start() -> None:
        if procs is not None:
            procs.write_text(str(os.getpid()))
        os.nice(19)
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    return start


def run(setting: str, condition: str, settle: float, seconds: float) -> dict:
    threads, env = SETTINGS[setting]
    hog = subprocess.Popen([sys.executable, "-c", HOG]) if condition == "one_core_busy" else None
    try:
        with one_core_quota() if condition == "quota_one_core" else contextlib.nullcontext() as procs:
            res = subprocess.run([sys.executable, __file__, "--child", threads, "--settle", str(settle),
                                  "--seconds", str(seconds)], env={**os.environ, **env}, capture_output=True,
                                 text=True, check=True, preexec_fn=_start_child(procs))
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="counted training per setting")
    ap.add_argument("--rounds", type=int, default=2, help="alternations of all settings per condition")
    ap.add_argument("--settle", type=float, default=30.0, help="auto: training before counting starts")
    ap.add_argument("--warmup", type=float, default=5.0, help="a fixed count: training before counting starts")
    ap.add_argument("--conditions", default=",".join(CONDITIONS), help="comma-separated, of " + ", ".join(CONDITIONS))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.settle, args.seconds)))
        return
    if len(os.sched_getaffinity(0)) < 2:
        sys.exit("bench/thread_count.py needs two CPUs this process may use")
    conditions = args.conditions.split(",")
    if set(conditions) - set(CONDITIONS):
        sys.exit(f"--conditions: unknown {sorted(set(conditions) - set(CONDITIONS))}; known: {', '.join(CONDITIONS)}")
    if "quota_one_core" in conditions and _cpu_controller() is None:
        print("bench/thread_count.py: no writable cgroup cpu controller here; skipping quota_one_core", file=sys.stderr)
        conditions.remove("quota_one_core")
    out: dict = {"bench": "thread_count", "model": "shipped base car model", "batch_size": 2,
                 "priority": "SCHED_IDLE, nice 19", "cpus": len(os.sched_getaffinity(0)), "rounds": args.rounds,
                 "seconds": args.seconds, "settle_s": args.settle, "warmup_s": args.warmup}
    for condition in conditions:
        rates: dict[str, list[float]] = {s: [] for s in SETTINGS}
        for _ in range(args.rounds):
            for setting in SETTINGS:
                r = run(setting, condition, args.settle if setting == "auto" else args.warmup, args.seconds)
                rates[setting].append(r["steps_per_s"])
                if setting == "auto":
                    out.setdefault(f"{condition}_auto_threads_at_end", []).append(r["threads_at_end"])
                    out.setdefault(f"{condition}_auto_changes_at_s", []).append(r["changes_s"])
        for setting, values in rates.items():
            out[f"{condition}_{setting}_steps_per_s"] = round(statistics.median(values), 3)
        best_fixed = max(out[f"{condition}_fixed_2_steps_per_s"], out[f"{condition}_fixed_1_steps_per_s"])
        out[f"{condition}_auto_vs_best_fixed"] = round(out[f"{condition}_auto_steps_per_s"] / best_fixed, 3)
        out[f"{condition}_auto_vs_fixed_2"] = round(out[f"{condition}_auto_steps_per_s"]
                                                    / out[f"{condition}_fixed_2_steps_per_s"], 3)
    out["load_avg_1m"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
