"""Train the shipped base car model from nothing, score it held out, and (with --ship) ship it.

The recipe of docs/model.md, as the commands it runs: generate the training and validation worlds,
train 60 CPU-minutes from scratch (run 1), continue 60 more from run 1 with the decode-time NMS stored
(run 2), then three times 60 more with the learning rates halved again each time (runs 3 to 5), score
the last on the held-out sequences. Every step is skipped when its output exists, and an
interrupted training continues from its resume file, so running it again picks up where it stopped.
`--ship` copies it to edge_omen/model/weights/base_car.pt and writes base_car.json beside it: the
commands as they ran (from the checkpoints' own provenance), the minutes, the data and the scores that
tests/model/test_shipped_base_model.py holds the file to. Each run's optimiser steps per CPU-minute are
printed against the shipped card's, with a warning below 90 %: the recipe is a CPU-time budget, so a
slower CPU, or one shared with other work (OpenMP threads spin while they wait, which counts as CPU
time), trains fewer steps. Keep the machine to itself while it runs. Prints ONE JSON line.

    .venv/bin/python bench/base_model.py --workdir DIR [--ship]    # about 6.5 hours here (2 cores)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.report import machine  # noqa: E402
from edge_omen.sim.generate import DatasetSpec, current_manifest, own_dataset, write_dataset  # noqa: E402
from edge_omen.sim.rig import preset  # noqa: E402

WEIGHTS = ROOT / "edge_omen" / "model" / "weights"
TRAIN_DATA = {"sequences": 200, "seed": 1}  # 8 000 keyframes
VAL_DATA = {"sequences": 12, "seed": 2}  # 480 held-out keyframes
RUN = ["--classes", "car", "--stage", "both", "--epochs", "30,30", "--batch-size", "2", "--clip-length", "8",
       "--max-minutes", "60", "--clock", "cpu", "--threads", "2", "--cache-mb", "2048"]
NMS_RADIUS_M = "2"
# Peak learning rates (stage 1, stage 2) of each run: run 1 from scratch, then each from the one before,
# halved each time.
LEARNING_RATES = ("1e-3,5e-4", "5e-4,2.5e-4", "2.5e-4,1.25e-4", "1.25e-4,6.25e-5", "6.25e-5,3.125e-5")
# The shipped card's run that each run here repeats: the card's run 4 repeated run 3's rates on a shared
# machine, so its runs 5 and 6 are this recipe's runs 4 and 5.
SHIPPED_RUN = (0, 1, 2, 4, 5)


def edge_omen(*argv: str) -> str:
    cmd = [sys.executable, "-m", "edge_omen", *argv]
    print("+ edge-omen " + " ".join(argv), file=sys.stderr, flush=True)
    p = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, check=False)
    if p.returncode != 0:
        raise SystemExit(f"edge-omen {argv[0]} failed with exit code {p.returncode} (its message is above)")
    return p.stdout


def generate(out: Path, sequences: int, seed: int) -> list[str]:
    argv = ["sim", "generate", "--out", str(out), "--sequences", str(sequences), "--seed", str(seed),
            "--preset", "surround", "--jobs", "2"]
    plan = own_dataset(DatasetSpec(out, sequences, seed, preset("surround")), jobs=2)  # what that command makes
    if plan.todo:
        print(f"+ edge-omen {' '.join(argv)}  ({len(plan.todo)} of {sequences} sequences to write)", file=sys.stderr,
              flush=True)
        for _ in write_dataset(plan, jobs=2):
            pass
    return ["edge-omen", *argv]


def train(out: Path, *argv: str) -> None:
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        edge_omen("train", "--out", str(out), *argv)


def card(runs: list[Path], data_commands: list[str], eval_command: list[str], report: dict[str, Any],
         shipped: Path, world: str) -> dict[str, Any]:
    from edge_omen.model.checkpoint import read_meta
    from edge_omen.store.store import file_sha256

    metas = [read_meta(p) for p in runs]
    last = metas[-1]
    keep = ("cpu_minutes", "wall_minutes", "steps", "sequences", "clips", "peak_rss_mb")
    return {
        "file": shipped.name, "bytes": shipped.stat().st_size, "sha256": file_sha256(shipped),
        "classes": last.classes, "sim_version": last.sim_version, "world_fingerprint": world,
        "nms_radius_m": last.model_config["nms_radius_m"], "stages": last.stages,
        "commands": [" ".join(c) for c in data_commands] + [" ".join(m.train["command"]) for m in metas]
                    + [" ".join(eval_command)],
        "runs": [{k: m.train[k] for k in keep} for m in metas],
        "cpu_minutes": round(sum(m.train["cpu_minutes"] for m in metas), 1),
        "machine": f"{machine()['cpu']}, {os.cpu_count()} cores, no GPU",
        "validation": {"sim_generate": VAL_DATA, "preset": "surround", "sequences": report["sequences"]},
        "scores": report["summary"],
    }


def pace(run: Path, index: int) -> dict[str, Any]:
    """Optimiser steps per CPU-minute of a finished run against the shipped model's same run. The recipe
    is a CPU-time budget, so a slower machine trains fewer steps and scores lower: say so before shipping."""
    from edge_omen.model import shipped
    from edge_omen.model.checkpoint import read_meta

    t = read_meta(run).train
    here = t["steps"] / max(t["cpu_minutes"], 1e-9)
    card = shipped.base_model_card()
    ref = card["runs"][min(SHIPPED_RUN[index], len(card["runs"]) - 1)]
    there = ref["steps"] / max(ref["cpu_minutes"], 1e-9)
    ratio = here / there
    if ratio < 0.9:
        print(f"note: run {index + 1} trained {here:.0f} steps per CPU-minute here ({machine()['cpu']}), the shipped "
              f"model's {there:.0f} ({card['machine']}): with the same CPU-minutes it saw {ratio:.0%} of the steps, "
              "so expect lower scores than the shipped card's; compare them before --ship", file=sys.stderr)
    return {"steps_per_cpu_minute": round(here, 1), "shipped_steps_per_cpu_minute": round(there, 1),
            "pace_vs_shipped": round(ratio, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", type=Path, required=True, help="data, runs and the evaluation go here")
    ap.add_argument("--ship", action="store_true", help="copy the model and its card into edge_omen/model/weights")
    args = ap.parse_args()
    w = args.workdir.resolve()
    data = [generate(w / "train", **TRAIN_DATA), generate(w / "val", **VAL_DATA)]
    runs = [w / f"run{i + 1}" / "base_car.pt" for i in range(len(LEARNING_RATES))]
    train(runs[0], "--data", str(w / "train"), *RUN, "--lr", LEARNING_RATES[0], "--seed", "0", "--snapshot-every", "10")
    for i in range(1, len(runs)):
        train(runs[i], "--data", str(w / "train"), *RUN, "--lr", LEARNING_RATES[i], "--seed", str(i),
              "--snapshot-every", "15", "--init", str(runs[i - 1]), "--nms-radius", NMS_RADIUS_M, "--half")
    eval_argv = ["eval", "--model", str(runs[-1]), "--data", str(w / "val"), "--classes", "car", "--json",
                 "--out", str(w / "eval.md")]
    paces = [pace(run, i) for i, run in enumerate(runs)]
    report = json.loads(edge_omen(*eval_argv))
    shipped = runs[-1]
    if args.ship:
        WEIGHTS.mkdir(exist_ok=True)
        shipped = WEIGHTS / "base_car.pt"
        shutil.copyfile(runs[-1], shipped)
    world = current_manifest(w / "train")["world_fingerprint"]
    info = card(runs, data, ["edge-omen", *eval_argv], report, shipped, world)
    if args.ship:
        (WEIGHTS / "base_car.json").write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    car = report["summary"]["car"]
    print(json.dumps({"bench": "base_model", "car_AP": round(car["AP"], 4), "car_mAP_f": round(car["mAP_f"], 4),
                      "cpu_minutes": info["cpu_minutes"], "bytes": info["bytes"], "runs": paces,
                      "machine": info["machine"], "shipped": args.ship}))


if __name__ == "__main__":
    main()
