"""Peak RSS and step time of training the default model at the default batch, with and without a memory
budget that forces accumulation (micro-batch 1). Prints ONE JSON line.

Each run is `edge-omen train` in its own child process, so its peak RSS (VmHWM, the `done` record's
`peak_rss_mb`) is the training's alone; the runs alternate (free, budget, free, budget, ...). The budget
is chosen from the run's own measured floor (a child with `--plan-memory` only measures): halfway between the
floor and the floor plus one sample, so micro-batch 2 does not fit and micro-batch 1 does. Step time is
the median `step_s` over the optimiser steps after the first clip (warm-up). Data: simulated sequences of
the default six-camera rig (generated once into --data unless it holds *.mcap files). The machine may be
shared: `load_avg_1m` is printed beside the numbers.

    .venv/bin/python bench/train_memory.py [--data DIR] [--repeats 2] [--keyframes 16] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
CLIP_LENGTH = 4


def _train(data: Path, out: Path, threads: int, *extra: str) -> list[dict[str, Any]]:
    cmd = [sys.executable, "-m", "edge_omen", "train", "--data", str(data), "--classes", "car,pedestrian", "--out",
           str(out), "--model-preset", "default", "--stage", "1", "--epochs", "1", "--clip-length", str(CLIP_LENGTH),
           "--threads", str(threads), "--log-every", "1", "--checkpoint-every", "0", "--json", *extra]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONWARNINGS": "ignore"}
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if p.returncode != 0:
        raise SystemExit(f"train failed ({p.returncode}): {p.stderr.strip().splitlines()[-1]}")
    return [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]


def _summary(records: list[dict[str, Any]]) -> dict[str, Any]:
    steps = [r["step_s"] for r in records if r["event"] == "step"][CLIP_LENGTH:]
    plan = next((r for r in records if r["event"] == "memory_plan"), None)
    return {"peak_rss_mb": records[-1]["peak_rss_mb"], "step_s": round(statistics.median(steps), 3), "steps": len(steps),
            "micro_batch_size": plan["micro_batch_size"] if plan else 2}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "edge-omen-bench-train-memory")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--keyframes", type=int, default=16, help="per sequence; 2 sequences (one per batch stream)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if not list(args.data.glob("*.mcap")):
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        subprocess.run([sys.executable, "-m", "edge_omen", "sim", "generate", "--out", str(args.data), "--sequences", "2",
                        "--seed", "7", "--keyframes", str(args.keyframes), "--preset", "surround"],
                       check=True, env=env, capture_output=True)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.pt"
        plan = next(r for r in _train(args.data, out, args.threads, "--plan-memory")
                    if r["event"] == "memory_plan")
        budget = math.ceil((plan["floor_mb"] + plan["per_sample_mb"] / 2) / 0.95)
        runs: dict[str, list[dict[str, Any]]] = {"free": [], "budget": []}
        for _ in range(args.repeats):
            runs["free"].append(_summary(_train(args.data, out, args.threads)))
            runs["budget"].append(_summary(_train(args.data, out, args.threads, "--memory-budget-mb", str(budget))))
    med = {k: {"peak_rss_mb": statistics.median(r["peak_rss_mb"] for r in v),
               "step_s": statistics.median(r["step_s"] for r in v), "micro_batch_size": v[0]["micro_batch_size"],
               "steps_timed": v[0]["steps"]} for k, v in runs.items()}
    print(json.dumps({
        "bench": "train_memory", "model_preset": "default", "batch_size": 2, "clip_length": CLIP_LENGTH,
        "cameras": 6, "threads": args.threads, "repeats": args.repeats,
        "free": med["free"], "budget": {"budget_mb": budget, **med["budget"]},
        "floor_mb": plan["floor_mb"], "per_sample_mb": plan["per_sample_mb"],
        "peak_ratio": round(med["budget"]["peak_rss_mb"] / med["free"]["peak_rss_mb"], 3),
        "step_time_ratio": round(med["budget"]["step_s"] / med["free"]["step_s"], 3),
        "runs": runs, "load_avg_1m": round(os.getloadavg()[0], 2),
    }))


if __name__ == "__main__":
    main()
