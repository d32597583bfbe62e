"""Every benchmark in one run, collected into a Markdown report and one JSON document.

Runs each `bench/*.py` script in its own process (one after the other, so they do not share the two
cores), keeps the one JSON line it prints, and renders every figure of it as a table; the benches'
own ratios (against a baseline measured in the same run) are what to compare across machines. The
machine (CPU, cores, memory, load before and after each bench) is recorded beside the figures.

    .venv/bin/python bench/report.py [--out docs/performance.md] [--json docs/performance.json]
        [--only NAME,.. [--merge]] [--quick] [--model BASE.pt]

`--quick` passes smaller sizes to each bench (for a smoke run; the report says so). Benches that need a
trained model (filter quality) use `--model`, else the shipped base model, else are skipped with the
reason. A bench that fails or times out is reported as such, with the tail of its stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


@dataclass(frozen=True)
class Bench:
    name: str
    what: str
    args: tuple[str, ...] = ()
    quick: tuple[str, ...] = ()
    needs_model: bool = False
    timeout_s: int = 1800


BENCHES = (
    Bench("recorder", "recorder headroom and CPU per second of drive; store operations at 100k sequences",
          quick=("--seconds", "5")),
    Bench("sim_generate", "simulated-world generation per core", quick=("--sequences", "1", "--keyframes", "10")),
    Bench("metrics", "metrics speed (mAP_f, EPA, AP, AMOTA)", quick=("--logs", "5", "--frames", "20")),
    Bench("model_speed", "forecasting model: inference per keyframe, training step, peak RSS",
          quick=("--frames", "5", "--steps", "5")),
    Bench("aggregation_speed", "multi-view aggregation: the cameras that see, side by side, against every camera",
          quick=("--rounds", "1", "--steps", "3", "--frames", "3")),
    Bench("thread_count", "training threads: fixed 2 / 1 / OMP PASSIVE against auto, alone and beside a busy core",
          quick=("--rounds", "1", "--seconds", "5", "--settle", "30")),
    Bench("parked_training", "the step's training beside the parked vehicle's recorder: recording against paused",
          quick=("--rounds", "1", "--seconds", "5", "--settle", "15")),
    Bench("train_memory", "training with and without a memory budget: peak RSS and step time",
          quick=("--repeats", "1", "--keyframes", "8")),
    Bench("segment_speed", "segmenter latency per six-camera keyframe, OpenCV DNN against onnxruntime",
          quick=("--frames", "4")),
    Bench("filter_quality", "pseudo-labelling and the keypoint-voting filter against the simulated truth",
          quick=("--sequences", "2"), needs_model=True, timeout_s=3600),
    Bench("replay_speed", "replay selection (motion queries, image features) against plain inference per keyframe",
          quick=("--sequences", "1", "--keyframes", "8"), needs_model=True),
    Bench("forecast_ceiling", "mAP_f of the model's detections with its forecasts, constant velocity, and labelled futures",
          quick=("--sequences", "1"), needs_model=True),
    Bench("nuscenes_import", "nuScenes import at nuScenes image size", quick=("--scenes", "1", "--keyframes", "10")),
)


def machine() -> dict[str, object]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    import torch

    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": round(mem_gib, 1), "python": platform.python_version(),
            "torch": torch.__version__, "platform": platform.platform()}


def last_json_line(text: str) -> dict[str, object] | None:
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                continue
    return None


def run_bench(b: Bench, quick: bool, model: Path | None) -> dict[str, object]:
    script = ROOT / "bench" / f"{b.name}.py"
    if not script.exists():
        return {"bench": b.name, "status": "missing", "reason": f"{script} does not exist"}
    argv = [sys.executable, str(script), *b.args, *(b.quick if quick else ())]
    if b.needs_model:
        if model is None:
            return {"bench": b.name, "status": "skipped", "reason": "needs a trained model: pass --model"}
        argv += ["--model", str(model)]
    load_before = os.getloadavg()[0]
    t0 = time.monotonic()
    try:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=b.timeout_s, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"bench": b.name, "status": "timeout", "reason": f"over {b.timeout_s} s", "command": _shown(argv)}
    wall = round(time.monotonic() - t0, 1)
    result = last_json_line(p.stdout)
    row: dict[str, object] = {"bench": b.name, "command": _shown(argv), "wall_s": wall,
                              "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2)}
    if p.returncode != 0 or result is None:
        tail = " | ".join(p.stderr.strip().splitlines()[-3:])
        return row | {"status": "failed", "reason": f"exit {p.returncode}: {tail or 'no JSON line printed'}"}
    return row | {"status": "ok", "result": result}


def _shown(argv: list[str]) -> str:
    return " ".join([".venv/bin/python", *(str(Path(a).relative_to(ROOT)) if a.startswith(str(ROOT)) else a
                                           for a in argv[1:])])


def flatten(d: object, prefix: str = "") -> list[tuple[str, object]]:
    """Nested JSON -> (dotted key, scalar) rows, lists of scalars joined."""
    if isinstance(d, dict):
        out: list[tuple[str, object]] = []
        for k, v in d.items():
            out += flatten(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(d, list):
        if all(not isinstance(v, (dict, list)) for v in d):
            return [(prefix, ", ".join(str(v) for v in d))]
        return [row for i, v in enumerate(d) for row in flatten(v, f"{prefix}[{i}]")]
    return [(prefix, d)]


def _old_report(path: Path) -> dict[str, Any]:
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        sys.exit(f"report: --merge needs the earlier report {path}: {e}")
    if not isinstance(old, dict) or not isinstance(old.get("benches"), list):
        sys.exit(f"report: {path} is not a report this script wrote; run without --merge")
    return old


def merged(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """`old` with the benches `new` ran replaced; a row measured by a rerun says when, and on what machine
    when it differs, since a report's figures are only comparable on one machine."""
    if old.get("quick") != new["quick"]:
        sys.exit("report: --merge mixes --quick and full sizes; run both the same way")
    rerun = {r["bench"]: r | {"rerun": new["date"]} | ({"machine": new["machine"]}
                                                        if new["machine"] != old.get("machine") else {})
             for r in new["benches"]}
    rows = [rerun.pop(r["bench"], r) for r in old["benches"]] + list(rerun.values())
    steps = [c for c in old["command"].split("; then ") if c != new["command"]]  # a rerun is said once, last
    return old | {"benches": rows, "command": "; then ".join([*steps, new["command"]])}


def markdown(report: dict[str, object]) -> str:
    m = report["machine"]
    lines = ["# Performance report", "",
             f"Generated by `{report['command']}` on {report['date']} ({report['wall_s'] / 60:.1f} min).",
             f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB, Python {m['python']}, torch {m['torch']}.",
             "Each bench ran alone, one after the other; `load` is the 1-minute load average before and after it "
             "(other work on a shared machine inflates absolute times; the ratios are measured side by side in "
             "the same bench and hold up better)." + (" **Quick sizes** (a smoke run)." if report["quick"] else ""),
             "", "| bench | what | status | wall | load |", "|---|---|---|---:|---|"]
    for r in report["benches"]:
        what = next((b.what for b in BENCHES if b.name == r["bench"]), "")
        status = f"{r['status']}{': ' + str(r['reason']) if r.get('reason') else ''}" + \
            (f" (rerun {r['rerun']}" + (f" on {r['machine']['cpu']}" if r.get("machine") else "") + ")"
             if r.get("rerun") else "")
        lines.append(f"| {r['bench']} | {what} | {status} | "
                     f"{r.get('wall_s', '—')} s | {r.get('load_before', '—')} → {r.get('load_after', '—')} |")
    for r in report["benches"]:
        if r["status"] != "ok":
            continue
        lines += ["", f"## {r['bench']}", "", f"`{r['command']}`", "", "| figure | value |", "|---|---:|"]
        lines += [f"| {k} | {_fmt(v)} |" for k, v in flatten(r["result"]) if k != "bench"]
    return "\n".join(lines) + "\n"


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v).replace("|", "\\|")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "performance.md")
    ap.add_argument("--json", type=Path, default=ROOT / "docs" / "performance.json")
    ap.add_argument("--only", help="comma-separated bench names")
    ap.add_argument("--merge", action="store_true",
                    help="with --only: replace those benches' rows in the existing --json report (the rest are "
                         "kept as they were measured, each row says when) instead of writing a new report")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--model", type=Path, help="a trained model for the benches that need one")
    args = ap.parse_args()

    from edge_omen import durable

    model = args.model
    if model is None:
        from edge_omen.model.shipped import BASE_MODEL

        model = BASE_MODEL if BASE_MODEL.is_file() else None
    names = args.only.split(",") if args.only else [b.name for b in BENCHES]
    unknown = sorted(set(names) - {b.name for b in BENCHES})
    if unknown:
        sys.exit(f"report: unknown bench {unknown}; known: {', '.join(b.name for b in BENCHES)}")
    t0 = time.monotonic()
    rows = []
    for b in BENCHES:
        if b.name in names:
            print(f"report: {b.name} ...", file=sys.stderr, flush=True)
            rows.append(run_bench(b, args.quick, model))
            print(f"report: {b.name} {rows[-1]['status']}", file=sys.stderr, flush=True)
    report = {"command": " ".join(["bench/report.py", *sys.argv[1:]]), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "wall_s": round(time.monotonic() - t0, 1), "quick": args.quick, "machine": machine(), "benches": rows}
    ran_s = report["wall_s"]
    if args.merge:
        report = merged(_old_report(args.json), report)
    durable.atomic_write(args.out, markdown(report))
    durable.atomic_write_json(args.json, report)
    print(json.dumps({"bench": "report", "benches": {r["bench"]: r["status"] for r in rows},
                      "wall_s": ran_s, "out": str(args.out)}))


if __name__ == "__main__":
    main()
